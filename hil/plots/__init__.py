"""PNG figures (matplotlib, headless): the paper's figures, one HIL flight, a mintime plan."""

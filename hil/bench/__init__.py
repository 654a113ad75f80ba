"""``agro bench``: benchmark sections (figures for reports, never test assertions)."""

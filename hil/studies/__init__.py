"""Offline studies (steering reconfiguration, steering choice, smoothness tables): not part of the product."""

"""Built-in regimes plugins."""

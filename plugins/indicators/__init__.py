"""Built-in indicators plugins."""

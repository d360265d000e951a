"""Built-in normalisers plugins."""

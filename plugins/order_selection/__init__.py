"""Built-in order_selection plugins."""

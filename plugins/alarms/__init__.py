"""Built-in alarms plugins."""

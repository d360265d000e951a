"""Built-in isolator plugins (fault isolation from local scores)."""

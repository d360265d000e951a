"""Built-in estimators plugins."""

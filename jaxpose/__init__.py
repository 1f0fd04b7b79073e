"""jaxpose."""

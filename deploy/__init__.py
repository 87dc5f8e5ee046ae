"""lakefleet: deploy."""

"""lakefleet: actors."""

"""lakefleet: bench."""

"""lakefleet: replay."""

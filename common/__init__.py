"""lakefleet: common."""

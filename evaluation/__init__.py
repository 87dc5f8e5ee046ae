"""lakefleet: evaluation."""

"""lakefleet: learner."""

"""lakefleet's base: the lake, the network, the wire format, the runtime every process shares."""

"""The protocol: what travels between the roles. ``transition`` (the compact transition batch), ``wire`` (the
messages and their msgpack codec, with a version number), ``keys`` (the key layout). Builds on the lake only."""

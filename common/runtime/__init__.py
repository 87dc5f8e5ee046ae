"""The runtime: ``transport`` (Zenoh sessions, publishers, queries, liveliness), ``service`` (what every
long-running process shares: config, session, status reports, shutdown) and ``recording`` (what the processes
log to Rerun). Builds on the protocol and the lake."""

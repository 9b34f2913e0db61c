"""kfbank services: the I/O edge (zenoh node, MCAP record/replay, Rerun dashboard,
simulated test stand, command line). Parses config, then calls the pure kfbank library."""

"""The nodes: one file per node (a thin shell over the bus) beside the pure logic it runs, and the lockstep and realtime loops."""

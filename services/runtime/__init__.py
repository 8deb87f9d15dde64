"""Runtime room: the run profile shared by the service nodes, node scaffolding, process
group for the demo, the ``ecopilot demo`` command and the loop benchmarks."""

"""gleam-demo: a host and several synthetic-camera nodes on one machine, scored against ground truth."""

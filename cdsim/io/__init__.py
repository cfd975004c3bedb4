"""Input and output of a cdsim run: snapshots, logs, checkpoints, packings and exports."""

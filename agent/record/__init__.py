"""Record and replay the cell: MCAP files, failed-job snapshots, the offline explanation."""

"""What the routes call: ingest, commands, metrics, the model registry, rollouts, live streams."""

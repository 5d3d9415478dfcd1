"""One module per stage: each exposes run_<stage>(paths, config, progress) -> Result and knows nothing of the CLI."""

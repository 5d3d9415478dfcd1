"""On-disk artifacts: one module per format, each with read(), write(), FORMAT_VERSION and validation."""

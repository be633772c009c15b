"""Flight logs, residual computation, sequence datasets and importers."""

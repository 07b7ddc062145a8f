"""Benchmarks that print numbers (``make bench-*``); one module per benchmark, each with ``main()``."""

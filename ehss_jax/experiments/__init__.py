"""What is built on the engine: sweep specs and their variation tables, the sweep runner
and its Parquet store, gradient tuning, the worst-case plant search, Table 2, the default-gain
search and gains files.

Imports run downwards only: experiments use :mod:`ehss_jax.simulate` and
:mod:`ehss_jax.model`, never the report or the CLI.
"""

"""The on-disk format (FORMAT.md): the sample, its depth encoding and JSON record, keys, tar shards, the manifest
and the Parquet index. Everything above reads and writes sets through this package; it imports nothing above."""

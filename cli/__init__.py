"""The ``fsbench`` command line: thin click commands over the fsbench package."""

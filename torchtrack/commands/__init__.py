"""The command line (``cli``) and what only its commands use: the demo, the benchmark, the
experiments, the overlays and videos (``viz``), background subtraction (``masks``) and the
allocator's trim between sequences (``heap``)."""

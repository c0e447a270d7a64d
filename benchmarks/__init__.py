"""warprad's benchmarks: speed against error, where the time goes, and peers (``python -m benchmarks``)."""

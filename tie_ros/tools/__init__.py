"""tools: offline commands: train, evaluate, report, stability, charts and the benchmarks."""

"""Client programs: the simulator, data collection, evaluation and the benchmarks, local or remote."""

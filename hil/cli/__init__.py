"""The command line: each command a thin call into a room, plus `hil serve` and the benchmarks.
It sits on top and may import every room."""

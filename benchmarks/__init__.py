"""Speed and difficulty benchmarks, each printing one table of what it compares:
`python -m benchmarks.<name> --help` from the repository root."""

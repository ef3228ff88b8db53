"""Revision and machine tools: a change against an older revision, the network floor of a
run, thread and lever studies (`python -m benchmarks.dev.<name> --help`)."""

"""cellgate tools: the command line, the vcan (User-Mode Linux) harness, benchmarks."""

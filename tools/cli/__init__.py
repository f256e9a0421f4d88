"""The `cellgate` command line. Each subcommand is one module in tools/cli/commands/."""

"""visaflow subcommands, one module per area; each exposes COMMANDS."""

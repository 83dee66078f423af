"""ns-export subcommands of IPENS and the ns-export / ipens-export command."""

"""CLI subcommands, one module each; see `selfcal_ros.cli`. Keep imports of heavy libraries inside `func`."""

"""The face of croptrail: the typer CLI, params.yaml -> typed stage configs, executors and progress."""

"""The command line: ``app`` (the typer application and ``phalanx run``/``reproduce``),
``commands`` (the other subcommands), ``progress`` (progress bars over chunks of a run),
``compile_cache`` (JAX's persistent compilation cache), ``render_worker`` (the optional
helper process that writes figures while the main process computes)."""

"""The command line: ``app`` (the typer application, ``phalanx run``/``reproduce``, and the
:class:`~phalanx.cli.app.Settings` read from the environment once, at the start),
``commands`` (the other subcommands), ``progress`` (progress bars over chunks of a run),
``compile_cache`` (JAX's persistent compilation cache), ``render_worker`` (the optional
helper processes that write outputs while the main process computes)."""

"""Pydantic schemas of what users write: ``scenario`` (scenario files and the System they
build), ``controllers`` (each controller's keys and the registry of controller kinds),
``adaptive`` (the adaptive fuzzy H-infinity controller's keys), ``plugins`` (user formation
potentials), ``sweep`` (sweep files), ``compare`` (comparison study files)."""

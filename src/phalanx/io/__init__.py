"""Results on disk and on screen: ``results`` (the run as an xarray Dataset and NetCDF),
``plotting`` (figures), ``animation`` (GIF/MP4), ``report`` (one self-contained HTML page),
``outputs`` (the plan of what a run writes, and the one function that writes it)."""

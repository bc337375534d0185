"""The paper's mathematics as pure JAX functions and pytrees, one topic a module.

``robots`` (unicycle dynamics, eq. (1)), ``lookahead`` (the look-ahead point and its
input matrix, eqs. (6)-(9)), ``formations`` (artificial potentials, eqs. (3)-(5) and
(51)), ``geometry`` (shapes from distance tables, similarity fits), ``fuzzy`` (fuzzy sets
and basis functions, eqs. (26)-(29)), ``riccati`` (the Riccati equation (37)), ``sensing``
(measurements and noise), ``events`` (disturbances and robot failures), ``actuators``
(saturation, dead-zones, wheels). Nothing here knows about time loops, files or options.
"""

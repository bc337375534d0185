"""Speed tricks that reach into JAX internals or XLA options, kept in one private place.

``xla`` (XLA:CPU options, set only by an explicit call), ``rewrite`` (a jaxpr evaluator
that shares sin/cos and turns small batched dots into fused sums), ``fastmath``
(vectorisable float64 sin/cos), ``lanes`` (batches with the members on the minor axis),
``executables`` (compiled programs on disk, found before tracing; set only by an explicit
call).
Everything here has a plain-JAX equivalent that gives the same results to round-off.
"""

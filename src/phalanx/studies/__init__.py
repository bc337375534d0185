"""Many runs: ``batch`` (vmapped groups of scenarios), ``compare`` (controllers side by
side), ``complexity`` (cost per step against N), ``adaptation`` (what adaptation buys),
``sweep`` (parameter studies: plan, engine, store, report)."""

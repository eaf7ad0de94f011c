"""What every layer of cablesquad shares: errors, CLI error reporting, atomic writes, paths, version, splits.

Standard library only (its `cli` module may use click), so the numpy-only estimator runtime can import it.
"""

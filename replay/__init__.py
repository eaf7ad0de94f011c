"""The cascaded estimator over logs, audited in Rerun."""

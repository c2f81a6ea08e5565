"""Training, evaluating and calibrating the phase estimators (``exo phase``)."""

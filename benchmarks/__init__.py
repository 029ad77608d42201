"""Benchmarks of sklearn-qbsp against scikit-learn peers measured in the same run."""

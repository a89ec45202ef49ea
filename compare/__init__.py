"""The comparison harness and the ``hndr`` command line: runs the baselines, the
explicit solver (:mod:`hndr_classic`) and the implicit MLP (:mod:`hndr_neural`) on
the same bundles and shows where they differ."""

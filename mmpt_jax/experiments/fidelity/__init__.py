"""``mmpt fidelity``: the paper's claims beside one ``mmpt simulate`` run — what
the paper says and our thresholds (:mod:`~mmpt_jax.experiments.fidelity.paper`),
the run's numbers (:mod:`~mmpt_jax.experiments.fidelity.measures`), the
verdicts (:mod:`~mmpt_jax.experiments.fidelity.claims`), and the page with its
command (:mod:`~mmpt_jax.experiments.fidelity.page`)."""

"""Algorithm 1 at inference: one planner (:mod:`.planner`: gate, verify, choose, telemetry) with two candidate
generators, compositional steering for flow bases (:mod:`.flow`) and Gaussian perturbation for OpenVLA
(:mod:`.gaussian`); what each step did, on disk (:mod:`.telemetry`)."""

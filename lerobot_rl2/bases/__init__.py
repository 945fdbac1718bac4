"""The frozen base VLA: one interface for every kind (:mod:`.vla`: ``load_vla`` → ``FlowVLA`` for pi0 / pi0.5 /
SmolVLA, ``AutoregressiveVLA`` for OpenVLA), the flow adapters (:mod:`.flow`), OpenVLA (:mod:`.openvla`), loading
and weight fingerprints (:mod:`.loading`), latent aggregation (:mod:`.latents`) and tiny offline bases
(:mod:`.tiny`, :mod:`.tiny_vlm`)."""

"""Datasets RL² makes and reads: the base's latents and the one chunked-TD implementation (:mod:`.extraction`),
the detector's rollouts (:mod:`.rollouts`), scripted-expert demos (:mod:`.demos`) through crash-safe recording
(:mod:`.recording`), rephrase tables (:mod:`.rephrases`), and checks of a command's inputs (:mod:`.inputs`)."""

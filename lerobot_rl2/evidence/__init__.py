"""The evidence of a run: its seed blocks (:mod:`.seeds`), its episode records (:mod:`.records`), their statistics
(:mod:`.stats`) and the report computed from the records alone (:mod:`.report`, ``rl2-report``)."""

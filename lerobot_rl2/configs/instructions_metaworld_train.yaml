# Training-time phrasings of the in-domain Meta-World instructions (rl2-make-demos --env=metaworld
# --instructions_path=...; rl2-pipeline --suite=metaworld): episode k of a task is recorded with phrasing k mod 6, the
# instruction itself first. Kept apart from the test-time rephrases (configs/rephrases_metaworld.yaml); the held-out
# tasks' instructions are never trained on.
Press a button:
  - press the button
  - push a button
  - press the button on the box
  - press on the button
  - push the button on the wall box
Press a button from the top:
  - press the button from the top
  - push a button from the top
  - press the button on the box from the top
  - press on the button from the top
  - push the top button down

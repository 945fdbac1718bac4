# Training-time phrasings of the in-domain PiperX instructions (rl2-make-demos --instructions_path=...): episode k of
# a task is recorded with phrasing k mod (1 + len(list)), the instruction itself first. Real VLAs are trained on
# varied language; a base trained on one string per task fails on any other (0 % on the OOD prompts), and then no
# test-time method has anything to work with. Deliberately different from configs/rephrases_piperx.yaml (the
# test-time rephrases) and from the OOD prompts of the *_ood_prompt tasks.
put the red cube in the toolbox:
  - drop the red cube into the toolbox
  - the red cube should go in the toolbox
  - pick the red cube up and place it in the toolbox
  - put the red block inside the toolbox
  - move the red cube over to the tool box
put the carrot on the plate:
  - set the carrot onto the plate
  - the carrot should go on the plate
  - pick the carrot up and put it on the plate
  - place the orange carrot on the plate
  - move the carrot over to the dish

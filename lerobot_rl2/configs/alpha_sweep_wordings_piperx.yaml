# More unseen wordings of the in-domain PiperX instructions, for rl2-pipeline's alpha stage only: the detector's top
# α each run compose_adaptive under these (and the instructions) and the best one is kept. They are held out from the
# detector's rollouts (configs/detector_wordings_piperx.yaml) as well as from training and evaluation, so α is chosen
# on prompts that neither the base nor the detector has seen, as the evaluated OOD prompts are; rl2-pipeline refuses
# one that equals a trained, evaluated or detector wording. In the sweep each one's rephrases are the other three.
put the red cube in the toolbox:
  - pop the rosy cube into the mechanic's box
  - the red thing shaped like a dice belongs in the box with the pliers
  - the little red cube needs to go into the workman's case
  - tuck the red square block into the repair kit
put the carrot on the plate:
  - put the bunny's favourite snack on the saucer
  - arrange the root on the serving dish
  - the pointy orange food belongs on the plate
  - get the carrot stick onto the crockery

# Unseen wordings of the in-domain PiperX instructions, for the failure detector's rollouts only
# (rl2-pipeline's detector stage: `detector_wording_episodes` vanilla rollouts per wording). Same scene and goal,
# words the base was never trained on: descriptions of the object and the container by colour, use or shape,
# indirect requests. The base fails under most of them from the first steps, so the detector sees failures that
# the wording alone predicts, which in-domain rollouts never show it. Written independently of the OOD prompts of
# the *_ood_prompt / *_ood_mild tasks, of their rephrases and of the training phrasings: none of them is here, and
# rl2-pipeline refuses a wording that equals an evaluated instruction or one of its rephrases.
put the red cube in the toolbox:
  - the scarlet brick should end up inside the tool chest
  - tidy that ruby block into the case for hardware
  - stow the little red square thing with the wrenches
  - the cherry coloured block is to be packed away with the hammers
  - clear the red die off the table into the toolkit
  - return the red toy block to the tool container
  - the block the colour of a tomato goes where the spanners live
  - drop the red brick in the chest of tools
put the carrot on the plate:
  - serve the root vegetable on the dish
  - the food rabbits love goes onto the white dish
  - plate up the orange root
  - lay the long orange snack on the round platter
  - the veggie stick from the garden belongs on the china
  - move the orange root onto the tableware
  - give me the crunchy vegetable on a dish
  - rest the carrot on the porcelain
put the red cube on the towel:
  - the scarlet brick should end up lying on the cloth
  - rest that ruby block on the fabric square
  - the little red square thing goes onto the tea cloth
  - lay the cherry coloured block on the rag
  - the block the colour of a tomato belongs on the blue cloth
  - move the red die over onto the dishcloth
  - set the red toy block down on the linen
  - leave the red brick on top of the towel

# Instruction rephrases for the bundled PiperX tasks (--policy.rephrases_path=configs/rephrases_piperx.yaml).
# Each instruction (exactly as the env's task_description) maps to 7 rephrases: with the instruction itself,
# the paper's P = 8 prompts per replanning step. Written by hand in the style of RL2-VLA's LLM rephrases:
# same goal, different wording; no new information.
put the red cube in the toolbox:
  - place the red cube into the toolbox
  - pick up the red block and drop it in the tool box
  - move the red cube inside the toolbox
  - grab the red cube and put it into the toolbox
  - the red cube goes in the toolbox
  - put the small red block in the toolbox
  - store the red cube in the tool box
put the carrot on the plate:
  - place the carrot onto the plate
  - pick up the carrot and set it on the plate
  - move the carrot to the plate
  - grab the carrot and put it on the plate
  - the carrot goes on the plate
  - put the orange carrot on the white plate
  - lay the carrot down on the plate
put the tape in the toolbox:
  - place the roll of tape into the toolbox
  - pick up the tape and drop it in the tool box
  - move the tape inside the toolbox
  - grab the tape roll and put it into the toolbox
  - the tape goes in the toolbox
  - put the tape roll in the toolbox
  - store the tape in the tool box
put the screwdriver in the toolbox:
  - place the screwdriver into the toolbox
  - pick up the screwdriver and drop it in the tool box
  - move the screwdriver inside the toolbox
  - grab the screwdriver and put it into the toolbox
  - the screwdriver goes in the toolbox
  - put the screwdriver away in the toolbox
  - store the screwdriver in the tool box
put the green cube in the basket:
  - place the green cube into the basket
  - pick up the green block and drop it in the basket
  - move the green cube inside the basket
  - grab the green cube and put it into the basket
  - the green cube goes in the basket
  - put the small green block in the basket
  - drop the green cube into the basket
put the red cube on the towel:
  - place the red cube onto the towel
  - pick up the red block and set it on the towel
  - move the red cube to the towel
  - grab the red cube and put it on the towel
  - the red cube goes on the towel
  - put the small red block on the blue towel
  - lay the red cube down on the towel
put the carrot in the basket:
  - place the carrot into the basket
  - pick up the carrot and drop it in the basket
  - move the carrot inside the basket
  - grab the carrot and put it into the basket
  - the carrot goes in the basket
  - put the orange carrot in the basket
  - drop the carrot into the basket
the small crimson block belongs with the tools, take care of it:
  - the little crimson block should be with the tools, handle it
  - take care of the small crimson block, it belongs with the tools
  - the tiny dark-red block goes where the tools are
  - deal with the small crimson block so it is with the tools
  - the crimson block belongs among the tools, see to it
  - tidy the small crimson block away with the tools
  - that small crimson block has its place with the tools
set the orange vegetable down where dinner is served:
  - put the orange vegetable down where dinner gets served
  - place the orange vegetable where dinner is served
  - leave the orange vegetable where we serve dinner
  - the orange vegetable goes where dinner is served
  - set the orange veggie down where dinner is served
  - move the orange vegetable to where dinner is served
  - put the orange vegetable where the dinner is served
the red cube belongs in the toolbox, take care of it:
  - the red cube belongs in the toolbox, see to it
  - the red cube goes with the toolbox, deal with it
  - take care of the red cube, it belongs in the toolbox
  - the red cube has its place in the toolbox
  - see that the red cube ends up in the toolbox
  - the red cube should be in the toolbox, handle it
  - make sure the red cube is in the toolbox
set the carrot down where dinner is served:
  - put the carrot down where dinner is served
  - place the carrot where dinner gets served
  - leave the carrot where we serve dinner
  - the carrot goes where dinner is served
  - set the carrot where dinner is served
  - move the carrot to where dinner is served
  - put the carrot where dinner will be served

# Unseen wordings of the in-domain Meta-World instructions, for the failure detector's rollouts only
# (rl2-pipeline --suite=metaworld, detector stage: `detector_wording_episodes` vanilla rollouts per wording; LeRobot's
# env is told each one by rl2-collect-rollouts --reworded_tasks). Same scene and goal, words the base was never
# trained on: the button by colour or use, the motion described, indirect requests. Written apart from the training
# phrasings (instructions_metaworld_train.yaml), the test-time rephrases (rephrases_metaworld.yaml) and the held-out
# wall tasks; rl2-pipeline refuses a wording that equals one of those.
Press a button:
  - give the switch on the box a firm poke
  - activate the crimson switch straight ahead
  - the red knob on the box needs to be pushed in
  - make the light switch click by poking it forward
  - depress the plunger sticking out of the casing
  - move the hand forward until the red disc gives way
  - jab the round control on the front panel
  - the box has a red switch, push it until it clicks
Press a button from the top:
  - give the switch on the box a firm poke downward
  - activate the crimson switch from overhead
  - the red knob on the box top needs to be pushed in
  - lower the hand onto the plunger and sink it
  - depress the plunger facing the ceiling
  - bring the gripper down until the red disc gives way
  - jab the round control on the upper panel
  - the box has a red switch on top, push it until it clicks

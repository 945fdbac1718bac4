# Instruction rephrases for the Meta-World button-press family (rl2-pipeline --suite=metaworld;
# --policy.rephrases_path=configs/rephrases_metaworld.yaml). Keys are LeRobot's Meta-World task descriptions
# (lerobot/envs/metaworld_config.json), exactly as --env.type=metaworld gives them; 7 rephrases each, so with the
# instruction itself P = 8 prompts. Same goal, different wording, no new information.
Press a button:
  - push the button
  - press the button in front of you
  - hit the button
  - press down on the button
  - push the red button in
  - reach out and press the button
  - press the button with the gripper
Press a button from the top:
  - push the button down from above
  - press the button from above
  - hit the button from the top
  - press down on the button from overhead
  - push the red button down
  - come from above and press the button
  - press the button downward with the gripper
Bypass a wall and press a button:
  - go around the wall and push the button
  - get past the wall and press the button
  - avoid the wall and hit the button
  - press the button behind the wall
  - reach around the wall to press the button
  - move past the wall, then push the button
  - press the button without hitting the wall
Bypass a wall and press a button from the top:
  - go around the wall and push the button down from above
  - get past the wall and press the button from above
  - avoid the wall and hit the button from the top
  - press the button behind the wall from overhead
  - reach over the wall and press the button down
  - move past the wall, then push the button downward
  - press the button from the top without hitting the wall

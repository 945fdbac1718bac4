# The metaworld suite's seed blocks. A command started at --seed=s resets its episode i with env seed s + i
# (lerobot-eval); rl2-make-demos and rl2-collect-rollouts use seeds below 10^8 (seed * 10^6 + episode).
# Every block is [start, stop). Read by lerobot_rl2.evidence.seeds; the pipeline refuses a run outside its block.
seed_blocks:
  train: [0, 100000000]                # demos and the detector's rollouts
  validation: [500000000, 1000000000]  # every choice: the alpha stage and any sweep
  test: [1000000000, 2000000000]       # the eval stage only, once per published configuration
  # eval seed k starts its episodes at test start + k * test_stride (so no two seeds share an initial state)
  test_stride: 1000000

# What a run is made on (rl2-pipeline --suite=metaworld): LeRobot's --env.type=metaworld (button-press family); OOD =
# held-out members of the trained family (a wall in the way). Each --scale named under scale_overrides is the piperx
# suite's with the fields there changed (fields of lerobot_rl2.pipeline.config.Scale); the suite has no other scales.
env_type: metaworld
default_scale: small  # the scale rl2-pipeline --suite=metaworld runs without --scale
title: Meta-World (button-press family)
rephrases: rl2:rephrases_metaworld.yaml
instructions: rl2:instructions_metaworld_train.yaml
detector_wordings: rl2:detector_wordings_metaworld.yaml
scales_from: piperx
# LeRobot's env fixes 500-step episodes (success ends one) and 480² frames (~0.13 s a render on 2 CPU cores with
# software rendering; evaluations and rollouts render only the frames the policy reads, every n_action_steps: see
# docs/pipeline.md). The base rarely fails in-domain, so the detector's failures come from
# its rollouts under unseen wordings (two episodes each, so that validation holds some too) and from other Meta-World
# tasks, scenes it does not know (a button on a coffee machine, a handle, a wall before a goal; never trained nor
# evaluated on): trained on the wordings' failures alone, the detector fired too late on the wall tasks. No alpha
# sweep (its wording runs would cost hours). env_batch 1: a vector env steps its finished envs until the last is done.
common: &metaworld
  episode_length: 500
  detector_task_file: null
  detector_rephrase_episodes: 1
  detector_wording_episodes: 2
  alpha_sweep_episodes: 0
  alpha_sweep_wording_episodes: 0
  env_batch: 1
  detector_other_tasks: [coffee-button-v3, handle-press-v3, reach-wall-v3]
  detector_other_episodes: 4
  in_domain: [button-press-v3, button-press-topdown-v3]
  ood: [button-press-wall-v3, button-press-topdown-wall-v3]
scale_overrides:
  smoke:
    <<: *metaworld
    ood: [button-press-wall-v3]
    rollout_episodes: 1
    detector_rephrase_episodes: 0
    detector_wording_episodes: 0
    detector_other_episodes: 0
  # sized so that a run ends within a few hours on 2 CPU cores: most of it is rendering
  small:
    <<: *metaworld
    demos_per_task: 30
    rollout_episodes: 10
    eval_episodes: 10
    eval_seeds: [2]  # eval seeds 0-1 are spent (docs/results/README.md)
  paper:
    <<: *metaworld

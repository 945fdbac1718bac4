# The piperx suite's seed blocks. A command started at --seed=s resets its episode i with env seed s + i
# (lerobot-eval); rl2-make-demos and rl2-collect-rollouts use seeds below 10^8 (seed * 10^6 + episode).
# Every block is [start, stop). Read by lerobot_rl2.evidence.seeds; the pipeline refuses a run outside its block.
seed_blocks:
  train: [0, 100000000]                # demos and the detector's rollouts
  validation: [500000000, 1000000000]  # every choice: the alpha stage and any sweep
  test: [1000000000, 2000000000]       # the eval stage only, once per published configuration
  # eval seed k starts its episodes at test start + k * test_stride (so no two seeds share an initial state)
  test_stride: 1000000

# What a run is made on (rl2-pipeline --suite=piperx): the env, its language tables (rl2:<file> names a table shipped
# here), and the sizes of each --scale (fields of lerobot_rl2.pipeline.config.Scale). OOD = unseen prompts of the
# trained tasks.
env_type: piperx
# the scale rl2-pipeline (and scripts/run_demo.sh) runs without --scale: chosen on validation seeds
# (docs/results/README.md, "A stronger base")
default_scale: small_strong
title: the PiperX sim
rephrases: rl2:rephrases_piperx.yaml               # test-time rephrases of every task's instruction
instructions: rl2:instructions_piperx_train.yaml   # training-time phrasings: the demos' language augmentation
detector_wordings: rl2:detector_wordings_piperx.yaml  # unseen wordings, for the detector's rollouts only
alpha_wordings: rl2:alpha_sweep_wordings_piperx.yaml  # unseen by the detector too: the alpha stage
scales:
  # CI: minutes
  smoke:
    demos_per_task: 7
    image_size: 32
    base_steps: 4
    base_batch: 4
    base_lr: 1.0e-3
    chunk_size: 10
    steering_horizon: 4
    steering_steps: 4
    steering_batch: 8
    head_hidden: 32
    head_critics: 2
    verifier_steps: 10
    verifier_candidate_frames: 16
    rollout_episodes: 12
    rollout_seeds: [0]
    steering_rollout_episodes: 3
    steering_rollout_seeds: [10]
    detector_epochs: 5
    detector_grid_seeds: [0]
    detector_lambda_regs: [1.0e-3, 1.0e-2]
    eval_episodes: 1
    eval_seeds: [0]
    episode_length: 20
    num_prompts: 2
    samples_per_prompt: 2
    in_domain: [cube_in_toolbox, carrot_on_plate]
    ood: [cube_in_toolbox_ood_prompt]
    detector_task_file: rl2:piperx_detector_smoke_tasks.yaml
    detector_rephrase_episodes: 1
    detector_wording_episodes: 1
    alpha_sweep_episodes: 1
    alpha_sweep_wording_episodes: 1
    alpha_sweep_wordings: 2
  # sized for 2 CPU cores from measured costs (docs/results/piperx-small-novelty/from_scratch/stages.json,
  # 28 min in all): the base's 2000 steps at batch 32, 64 px take ~150 s; lr 1e-3 (SmolVLA's 1e-4 is for fine-tuning:
  # this base starts from random weights). The latents are written without images, so the steering head's 1000 steps
  # at batch 128 take ~140 s with its latents. The detector grid keeps λ_reg 1e-3 / 1e-2: their configs led the grid
  # (λ_reg 0.1 and 1.0 scored well below on validation AUC)
  small: &small
    demos_per_task: 50
    image_size: 64
    base_steps: 2000
    base_batch: 32
    base_lr: 1.0e-3
    chunk_size: 10
    steering_horizon: 4
    steering_steps: 1000
    steering_batch: 128
    head_hidden: 256
    head_critics: 4
    verifier_steps: 600
    verifier_candidate_frames: 4000
    rollout_episodes: 20
    rollout_seeds: [0, 1]
    steering_rollout_episodes: 25
    steering_rollout_seeds: [10, 11]
    detector_epochs: 100
    detector_grid_seeds: [0]
    detector_lambda_regs: [1.0e-3, 1.0e-2]
    eval_episodes: 20
    # eval seeds 0-5 are spent: choices were made after their results were seen; 9-11 are the test seeds of the
    # novelty test's configuration, run once after its validation pilot (docs/results/README.md)
    eval_seeds: [9, 10, 11]
    episode_length: 80
    num_prompts: 4
    samples_per_prompt: 3
    in_domain: [cube_in_toolbox, carrot_on_plate]
    ood: [cube_in_toolbox_ood_prompt, carrot_on_plate_ood_prompt]
    detector_rephrase_episodes: 10
    detector_wording_episodes: 10
    alpha_sweep_episodes: 10
    alpha_sweep_wording_episodes: 5
    # the first-step novelty test on beside SAFE's band: chosen by its validation pilot (docs/results/README.md,
    # "The novelty test in the default run")
    novelty_alpha: 0.1
  # the default: a stronger base, kept by its pilot against `small` on validation seeds (docs/results/README.md,
  # "A stronger base"): twice the demos and three times the base's steps, everything else small's
  small_strong:
    <<: *small
    demos_per_task: 100
    base_steps: 6000
  # for a GPU
  paper:
    demos_per_task: 200
    image_size: 224
    base_steps: 30000
    base_batch: 32
    base_lr: 1.0e-4
    chunk_size: 50
    steering_horizon: 4
    steering_steps: 100000
    steering_batch: 256
    head_hidden: 512
    head_critics: 10
    verifier_steps: 20000
    verifier_candidate_frames: 20000
    rollout_episodes: 100
    rollout_seeds: [0, 1, 2]
    steering_rollout_episodes: 100
    steering_rollout_seeds: [10, 11, 12]
    detector_epochs: 300
    detector_grid_seeds: [0, 1, 2]
    detector_lambda_regs: [1.0e-3, 1.0e-2, 1.0e-1, 1.0]
    eval_episodes: 50
    eval_seeds: [0, 1, 2]
    episode_length: 120
    num_prompts: 8
    samples_per_prompt: 5
    in_domain: [cube_in_toolbox, carrot_on_plate]
    ood: [cube_in_toolbox_ood_prompt, carrot_on_plate_ood_prompt]
    detector_rephrase_episodes: 25
    detector_wording_episodes: 25
    alpha_sweep_episodes: 50
    alpha_sweep_wording_episodes: 10

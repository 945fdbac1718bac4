# The metaworld suite's seed blocks. A command started at --seed=s resets its episode i with env seed s + i
# (lerobot-eval); rl2-make-demos and rl2-collect-rollouts use seeds below 10^8 (seed * 10^6 + episode).
# Every block is [start, stop). Read by lerobot_rl2.evidence.seeds; the pipeline refuses a run outside its block.
seed_blocks:
  train: [0, 100000000]                # demos and the detector's rollouts
  validation: [500000000, 1000000000]  # every choice: the alpha stage and any sweep
  test: [1000000000, 2000000000]       # the eval stage only, once per published configuration
  # eval seed k starts its episodes at test start + k * test_stride (so no two seeds share an initial state)
  test_stride: 1000000

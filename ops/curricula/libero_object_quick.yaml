# A short curriculum over four libero_object tasks (pick an object, place it in the basket).
# Each task adapts from the SFT base, warm-started from what the tasks before it stored in the
# memory. Not timed here: about 40k environment steps in all (evaluations included), which at the
# 40-90 steps/s PLATFORM.md measured with 2 workers on 2 cores is roughly 8-20 min (at most;
# successful episodes end early).
#
#   agentic-vla sft --task libero_object/0 --task libero_object/1 --demos 20 --run-dir runs/sft-libero-object
#   agentic-vla curriculum ops/curricula/libero_object_quick.yaml        # once, now
#   agentic-vla serve ops/curricula/libero_object_quick.yaml --cron "0 3 * * *"   # every night
#
# Schema: docs/curriculum.md. Relative paths are relative to the directory the command runs in.
base_checkpoint: runs/sft-libero-object/checkpoints/seed0
memory: runs/memory
run_dir: runs/curriculum-libero-object-quick
base_from: base          # "previous": start each task from the policy the one before ended with
defaults:                # AdaptRunConfig fields (flows/adapt_config.py) for every task
  iterations: 3
  grpo: {group_size: 4, batch_size: 8}
  reward: {kind: ars}
  eval_episodes: 10
  max_steps: 200         # libero_object's protocol length is 280; the expert needs ~195
  workers: 2             # environment worker processes on this machine
tasks:
  - libero_object/0
  - libero_object/1
  - libero_object/2      # unseen in SFT: the memory's warm start matters here
  - task: libero_object/3
    iterations: 5        # a per-task override

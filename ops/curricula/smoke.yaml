# The smallest curriculum that exercises everything (two tasks, one GRPO iteration each, tiny
# episodes): a check that the stack works, not an experiment. Measured here (2 shared cores): the
# first two commands below took 2 min 11 s together, the curriculum flow itself 55 s.
#
#   agentic-vla sft --task robosuite/lift --demos 2 --steps 200 --run-dir runs/sft-smoke
#   agentic-vla curriculum ops/curricula/smoke.yaml
#   agentic-vla serve ops/curricula/smoke.yaml --cron "*/30 * * * *" --run-now
base_checkpoint: runs/sft-smoke/checkpoints/seed0
memory: runs/curriculum-smoke/memory
run_dir: runs/curriculum-smoke
defaults:
  iterations: 1
  grpo: {group_size: 2, batch_size: 2, epochs: 1}
  eval_episodes: 1
  eval_before: true
  insert_threshold: 0.0  # store even a policy that never succeeded, so the memory visibly grows
  max_steps: 8
  workers: 0
tasks:
  - robosuite/lift
  - libero_object/0

"""The commands, one thin module each, named as the command (pyproject.toml [project.scripts]):

truss_train    truss-train    PPO training of a structure's controller (train/ppo/)
truss_eval     truss-eval     an exported policy or a model-based controller, deployed and judged
truss_rollout  truss-rollout  an open-loop deployment from a torque or tension table
truss_bench    truss-bench    throughput of the kernels and of PPO training
truss_mcap     truss-mcap     a logged deployment read back (train/mcap/reader.py)
truss_search   truss-search   the best open-loop tension profiles of a ring design (envs/controllers/ring_search.py)
truss_limit    truss-limit    the symmetric limit: the shortest gentle deployment per friction

open_loop (python3 -m train.commands.open_loop) writes the section's open-loop baseline schedule.
A command takes its structure (section, ring) by name from train/structures/ and imports no
other command module.
"""

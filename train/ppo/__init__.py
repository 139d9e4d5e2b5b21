"""The PPO machinery around rsl-rl: the run's settings (run_config), its directory (rundir), the
training loop and its hooks (trainer, runner), checkpoints, exports, the evaluation worker, the
memory check and the training throughput bench. What differs between the section and the ring
comes from the structure's training hooks (train/structures/)."""

"""The commands (train/commands/), the PPO machinery (train/ppo/), the structures they train and
evaluate (train/structures/), MCAP logging (train/mcap/)."""

import time

# when the command's process imported the package (a few ms after the interpreter started)
STARTED_S = time.time()

"""The PPO baseline of the paper's §5.1, on the same gym, state and action (rsl_rl's PPO)."""

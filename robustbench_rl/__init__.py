"""robustbench-rl: offline distributionally robust RL benchmark suite."""

__version__ = "0.1.0"

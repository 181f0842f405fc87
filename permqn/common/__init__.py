"""The plumbing every layer uses: errors, configs, map files, checkpoints, logging and the names of
the shipped models and configs. Nothing here imports another permqn layer."""

"""The LIBERO simulator side: envs with the datasets' conventions and their worker processes (libero_env),
the scripted demonstrator (scripted_expert, task_scene) and the demonstrations it records (demos)."""

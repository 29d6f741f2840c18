"""The reinforcement-learning glue: the main job's configuration (:mod:`~saft_warp.rl.config`), PPO presets on
rsl-rl (:mod:`~saft_warp.rl.ppo`), the environment with the VLM reward (:mod:`~saft_warp.rl.reward_env`),
pretraining to the operating point (:mod:`~saft_warp.rl.pretrain`), checkpoints and run folders
(:mod:`~saft_warp.rl.checkpoints`, :mod:`~saft_warp.rl.run_dir`) and the run itself
(:mod:`~saft_warp.rl.trainer`). The command line over them is :mod:`saft_warp.train`.
"""

"""PPO hyperparameters for the walker2d walking policy (brax ppo.train on MJX, 2-core CPU)."""

import ml_collections


def get_config():
  c = ml_collections.ConfigDict()
  c.system = "walker2d"
  c.seed = 0
  c.restore_from = ""  # a policy directory to warm-start from ("": fresh networks)
  # Env: PD-target offsets of up to action_scale rad around the reference of the next phase.
  c.action_scale = 0.5
  # Reward weights (velocity, orientation, pose). The original's (0.05, 0.05, 0.9)
  # gave a policy that stepped in place (v_x ~ 0 after 4M steps): the speed term was too weak
  # to pay for progress, so velocity gets 0.25 here, taken from the pose term, which stays dominant.
  c.reward_velocity = 0.25
  c.reward_orientation = 0.05
  c.reward_pose = 0.7
  # Training perturbations: the collection's pushes (p = 1 m/s at a 1/61 rate) and a little
  # target noise, so the policy learns to recover from what collection will do to it.
  c.train_action_noise = 0.05
  c.train_push_scale = 1.0
  c.eval_action_noise = 0.05
  c.eval_push_scale = 1.0
  # PPO: 41k env steps per iteration, 64 minibatch updates of 2,560 samples each.
  c.num_timesteps = 12_000_000
  c.episode_length = 1000
  c.num_envs = 512
  c.unroll_length = 20
  c.batch_size = 128
  c.num_minibatches = 16
  c.num_updates_per_batch = 4
  c.learning_rate = 5e-4
  c.entropy_cost = 1e-3
  c.discounting = 0.97
  c.gae_lambda = 0.95
  c.clipping_epsilon = 0.2
  c.max_grad_norm = 1.0
  c.reward_scaling = 1.0
  c.normalize_observations = True
  c.num_evals = 13
  c.num_eval_envs = 64
  # Networks
  c.policy_hidden = (128, 128)
  c.value_hidden = (256, 256)
  c.init_noise_std = 0.3
  return c

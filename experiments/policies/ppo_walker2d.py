"""PPO hyperparameters for the walker2d walking policy (brax ppo.train; one command from
scratch in two stages, walking then pushes, sized to train in under an hour on a 2-core CPU).
docs/policies.md tells what earlier rounds tried and measured."""

import ml_collections


def get_config():
  c = ml_collections.ConfigDict()
  c.system = "walker2d"
  c.seed = 0
  c.restore_from = ""  # a policy directory to warm-start from ("": fresh networks)
  # Physics of training: "native" MuJoCo (systems/native.py: the same MJCF and solver, 2.3x the
  # PPO env steps/s of MJX on this CPU, updates included) or "mjx". Evaluation runs on MJX.
  c.backend = "native"
  # Env: PD-target offsets of up to action_scale rad around the reference's feedforward targets
  # (systems/servo.py). With kp 300 and the feedforward carrying the gait, 0.5 rad is 150 N m of
  # correction; the probe that first walked at 1 m/s used the same range.
  c.action_scale = 0.5
  # A symmetric policy (policies/obs.py), as the original's experts: it sees the state
  # reflected in the second half cycle and learns one half cycle. A probe here reached at 4M
  # steps the reward that the plain policy reached at 6M.
  c.mirror = True
  # Reward weights (velocity, orientation, pose). The original's (0.05, 0.05, 0.9) gave a
  # policy that stepped in place: the speed term was too weak to pay for progress. 0.25 (from
  # the pose term) walked calm episodes at 0.44 m/s after 6M steps, so 0.4 here, the pose term
  # still the largest; its width is 0.5 m/s (the original's 1 m/s is nearly flat between 0.5
  # and 1.5 m/s: earlier policies settled at 0.5).
  c.reward_velocity = 0.4
  c.reward_velocity_width = 0.5
  c.reward_orientation = 0.05
  c.reward_pose = 0.55
  # No action-rate penalty: on the keyframe reference it cost more than the reward (0.85 against
  # 0.68 per step at the start of the pushed stage) and cost speed and push robustness; the
  # planted reference and its feedforward carry the gait instead (docs/policies.md).
  c.reward_action_rate = 0.0
  c.walk_reward_action_rate = 0.0
  # Walking first: a stage without pushes (the original never trained with any); a probe
  # with kp 300 servos walked 1 m/s calm after 6M steps; 8M here, for the filtered servos.
  c.walk_timesteps = 8_000_000
  c.walk_num_evals = 8
  # Then the collection's pushes (p = 1 m/s at a 1/61 rate) and a little target noise, from
  # the walking stage's policy, so it learns to recover from what collection will do to it.
  c.train_action_noise = 0.05
  c.train_push_scale = 1.0
  c.eval_action_noise = 0.05
  c.eval_push_scale = 1.0
  # PPO: 41k env steps per iteration, 64 minibatch updates of 2,560 samples each.
  c.num_timesteps = 6_000_000  # the pushed stage, after walk_timesteps
  c.episode_length = 1000
  c.num_envs = 512
  c.unroll_length = 20
  c.batch_size = 128
  c.num_minibatches = 16
  c.num_updates_per_batch = 4
  c.learning_rate = 5e-4
  c.entropy_cost = 1e-3
  # 0.99 looks about 5 s ahead at 20 Hz, beyond the 3 s between pushes (0.97: 1.6 s).
  c.discounting = 0.99
  c.gae_lambda = 0.95
  c.clipping_epsilon = 0.2
  c.max_grad_norm = 1.0
  c.reward_scaling = 1.0
  c.normalize_observations = True
  c.num_evals = 8
  c.num_eval_envs = 64
  # Networks
  c.policy_hidden = (128, 128)
  c.value_hidden = (256, 256)
  c.init_noise_std = 0.3
  return c

"""Walking policies for the bipeds: a brax env on MJX, PPO training, inference, evaluation."""

"""TensorBoard curves (tensorboardX) beside a run's JSON log: the L2CDS trainer's metrics.jsonl
and the walking policies' progress.jsonl."""


class Curves:
  """TensorBoard event files beside metrics.jsonl: one scalar per member and term, tagged
  `<member>/<term>` (tensorboardX, a dependency of brax already)."""

  def __init__(self, workdir):
    from tensorboardX import SummaryWriter  # import time (~0.3 s): only when a run trains
    self._writer = SummaryWriter(logdir=str(workdir), flush_secs=30)

  def write(self, step, members):
    for member, terms in members.items():
      for term, value in terms.items():
        self._writer.add_scalar(f"{member}/{term}", value, step)

  def close(self):
    self._writer.close()

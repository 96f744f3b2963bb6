"""TensorBoard curves (tensorboardX) beside a run's JSON log: the L2CDS trainer's metrics.jsonl
and the walking policies' progress.jsonl."""

import sys
import threading

CLOSE_TIMEOUT_S = 10.0  # the curves are a convenience: never wait on them for ever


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
    """Flushes and closes the event file, waiting at most CLOSE_TIMEOUT_S for the writer's
    thread (metrics.jsonl, written beside it, holds the same figures)."""
    closer = threading.Thread(target=self._writer.close, daemon=True)
    closer.start()
    closer.join(CLOSE_TIMEOUT_S)
    if closer.is_alive():
      sys.stderr.write(f"TensorBoard curves: closing took over {CLOSE_TIMEOUT_S:g} s; left it "
                       "(metrics.jsonl holds the same figures)\n")

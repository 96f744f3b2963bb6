"""TensorBoard curves beside a run's JSON log: the L2CDS trainer's metrics.jsonl and the walking
policies' progress.jsonl."""

import pathlib
import socket
import struct
import time

from l2cds_jax.io import writing


class Curves:
  """TensorBoard event files beside metrics.jsonl: one scalar per member and term, tagged
  `<member>/<term>`, in tensorboardX's event format (a dependency of brax already).

  Written here, in the caller's thread, each point as it comes: tensorboardX's own writer hands
  events to a thread through a bounded queue, and when that thread dies (a full disk) the
  queue fills and the next point blocks the run for ever, past any signal. A write that fails
  is a WriteError naming the file, like any other output of the run."""

  def __init__(self, workdir):
    from tensorboardX.proto import event_pb2  # import time (~0.3 s): only when a run trains
    from tensorboardX.record_writer import masked_crc32c

    self._event, self._crc = event_pb2.Event, masked_crc32c
    self.path = pathlib.Path(workdir) / f"events.out.tfevents.{int(time.time())}.{socket.gethostname()}"
    try:
      self._file = open(self.path, "ab", buffering=0)  # nothing held back for a close to retry
    except OSError as e:
      raise writing.cannot_write(self.path, e) from None
    self._write([self._event(wall_time=time.time(), file_version="brain.Event:2")])

  def _record(self, event):
    data = event.SerializeToString()
    header = struct.pack("Q", len(data))
    return header + struct.pack("I", self._crc(header)) + data + struct.pack("I", self._crc(data))

  def _write(self, events):
    data = memoryview(b"".join(map(self._record, events)))
    try:
      while data:
        data = data[self._file.write(data):]
    except OSError as e:
      raise writing.cannot_write(self.path, e) from None

  def write(self, step, members):
    from tensorboardX.summary import scalar

    now = time.time()
    self._write([self._event(wall_time=now, step=int(step), summary=scalar(f"{member}/{term}", value))
                 for member, terms in members.items() for term, value in terms.items()])

  def close(self):
    self._file.close()

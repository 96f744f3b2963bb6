"""The pipeline's progress lines (its stages, its cache, publishing), each stamped with the time."""

import time


def log(msg):
  print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

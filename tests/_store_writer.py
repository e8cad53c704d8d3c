"""Helper for tests/test_store.py: add ratings in a loop until killed.

Usage: python _store_writer.py DB_PATH RUN_ID [PAUSE_S]

After each ``RatingStore.add`` returns it prints ``ACK <episode_id>`` (flushed), so
the parent knows that rating was acknowledged as stored, then sleeps ``PAUSE_S``
seconds (default 0.002), so the writer does not run far ahead of the parent reading
its output: the kill then lands near the last ACK read, where a store that
acknowledged ratings before committing them would lose some. Rating i has outcome
``[i, i / 7, -i]`` and rating ``1.5 * i``.
"""

from __future__ import annotations

import sys
import time

from arl_wrappers.store import RatingStore


def main() -> None:
    path, run_id = sys.argv[1], sys.argv[2]
    pause = float(sys.argv[3]) if len(sys.argv) > 3 else 0.002
    store = RatingStore(path, run_id=run_id)
    print("READY", flush=True)
    for i in range(1_000_000):  # bounded, in case the parent never kills us
        episode_id = f"ep-{i}"
        store.add([float(i), i / 7.0, -float(i)], 1.5 * i, episode_id=episode_id, rater="writer")
        sys.stdout.write(f"ACK {episode_id}\n")
        sys.stdout.flush()
        time.sleep(pause)


if __name__ == "__main__":
    main()

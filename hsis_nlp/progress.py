"""What hsis says while it works: one line per stage.

On a terminal (the stream is a TTY) every stage has one line, updated in
place (tqdm): the stage's name, a bar when the stage knows its total (a
counter when it does not), the elapsed and the remaining time, and the
stage's latest message. When the stage ends its line is replaced by the
stage's time and its last message. Elsewhere (a pipe, a log file) the same
messages come as plain lines, counter updates at most one every
``interval`` seconds per stage. Warnings stand out: a line of their own,
``warning:`` in bold yellow on a terminal, ``hsis: warning:`` in plain
text.

The pipeline talks to it through :class:`hsis_nlp.pipeline.StageLog`:
``start(stage)``, ``count(stage, done, total, message)``, ``say(stage,
message)`` (also as ``progress(stage, message)``), ``warn(stage,
message)``, ``finish(stage, seconds)``.
"""

import sys
import time

_BOLD_YELLOW = "\033[1;33m"
_RESET = "\033[0m"


def _label(stage):
    return str(stage).replace("_", " ").replace("-", " ")


class Progress:
    """Progress lines of ``hsis skin`` on a stream (stderr by default).

    Parameters
    ----------
    stream : file, optional
        Default ``sys.stderr``.
    live : bool, optional
        Update lines in place; default: when ``stream`` is a terminal.
    interval : float
        Seconds between two plain counter lines of one stage.
    """

    def __init__(self, stream=None, live=None, interval=5.0):
        self.stream = sys.stderr if stream is None else stream
        if live is None:
            isatty = getattr(self.stream, "isatty", None)
            live = bool(isatty and isatty())
        self.live = live
        self.interval = float(interval)
        self.t0 = time.perf_counter()
        self._bar = None
        self._stage = None
        self._last = {}  # stage -> last message
        self._plain_at = {}  # stage -> time of the last plain counter line
        self._pending = None  # plain mode: (stage, message) not yet printed

    # -- the StageLog protocol ---------------------------------------------

    def __call__(self, stage, message):
        self.say(stage, message)

    def start(self, stage):
        self._close_bar()
        self._stage = _label(stage)
        self._last[self._stage] = ""
        if self.live:
            from tqdm import tqdm

            self._bar = tqdm(total=None, file=self.stream, leave=False, dynamic_ncols=True,
                             desc=f"{self._stage:<13}", unit="", mininterval=0.2,
                             bar_format="{desc} [{elapsed}]{postfix}")

    def count(self, stage, done, total=None, message=None):
        """A stage's counter (``done`` of ``total``, None when not known) and message."""
        label = _label(stage)
        if message:
            self._last[label] = message
        if self.live:
            bar = self._bar_for(label)
            if total is not None and bar.total != total:
                bar.total = total
                bar.bar_format = ("{desc} {bar:20} {n_fmt}/{total_fmt} "
                                  "[{elapsed}<{remaining}]{postfix}")
            elif total is None and done is not None and bar.total is None:
                bar.bar_format = "{desc} {n_fmt} [{elapsed}]{postfix}"
            if done is not None:
                bar.n = done
            if message:
                bar.set_postfix_str(message, refresh=False)
            bar.refresh()
            return
        now = time.perf_counter()
        if now - self._plain_at.get(label, -1e300) >= self.interval or (
                total is not None and done is not None and done >= total):
            self._plain_at[label] = now
            of = "" if done is None else (f"{done}/{total} " if total else f"{done} ")
            self._flush()
            self._line(label, of + (message or ""))

    def say(self, stage, message):
        """A stage's message: in its line on a terminal, a plain line elsewhere."""
        label = _label(stage)
        self._last[label] = message
        if self.live:
            bar = self._bar_for(label)
            bar.set_postfix_str(message, refresh=True)
        else:
            # printed when the next line comes; the stage's last one goes into its final line
            self._flush()
            self._pending = (label, message)

    def flush(self):
        """Print a pending message now (before a long step that reports nothing)."""
        self._flush()

    def warn(self, stage, message):
        """A warning, on a line of its own that stands out."""
        if self.live:
            self._write(f"{_BOLD_YELLOW}warning:{_RESET} {message}")
        else:
            self._flush()
            self._write(f"hsis: warning: {message}")

    def finish(self, stage, seconds):
        """The stage's final line: its time and its last message."""
        label = _label(stage)
        self._close_bar()
        if self._pending is not None and self._pending[0] != label:
            self._flush()
        self._pending = None
        last = self._last.get(label, "")
        self._write(f"{label:<13} {seconds:7.1f} s  {last}".rstrip())

    def close(self):
        self._flush()
        self._close_bar()

    # -- helpers ------------------------------------------------------------

    def _bar_for(self, label):
        if self._bar is None or self._stage != label:
            self.start(label)
        return self._bar

    def _close_bar(self):
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def _flush(self):
        if self._pending is not None:
            label, message = self._pending
            self._pending = None
            self._line(label, message)

    def _line(self, label, text):
        self._write(f"[{time.perf_counter() - self.t0:7.1f}s] {label:<13} {text}")

    def _write(self, text):
        if self._bar is not None:
            from tqdm import tqdm

            tqdm.write(text, file=self.stream)
        else:
            self.stream.write(text + "\n")
            self.stream.flush()

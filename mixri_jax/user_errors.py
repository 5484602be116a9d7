"""Command lines: a user's mistake is one line naming what is wrong; a bug keeps its traceback.

`run(main, program)` runs an absl main. An error counts as the user's when this project raised it on purpose:
an OSError, a ValueError (FormatError, ConfigMismatch, a bad config field) or a UserError (WorkdirLocked,
NoReadableCheckpoint, SaveFailed, NonFiniteError) whose innermost frame is in the project's own code, where every such
raise names the file or field at fault; a --config file that cannot be loaded; and a config field set under a
name it no longer has (config.RENAMED). Those print `program: <first line>` to stderr and exit
with status 1 (at once for an error marked `exits_at_once`, so that nothing prints after the line). The same
exception raised inside a library (numpy, jax, orbax), and every other exception, is a bug and keeps its
traceback; --verbose keeps the traceback of every error.
"""
import logging
import os
import sys

from absl import app, flags

from mixri_jax.config import renamed_in_argv


class UserError(Exception):
  """An error of the user's input or set-up, beyond OSError and ValueError; its message names what is wrong.

  `exits_at_once` marks an error raised while a library's threads still run and would print after its line
  (orbax's save threads after a failed save: their writes still in flight call back into event loops orbax has
  closed, and each prints a traceback when it lands, or at exit): `run` then ends the process right after the
  line, without the interpreter's shutdown."""
  exits_at_once = False


_VERBOSE = flags.DEFINE_bool('verbose', False, 'Show the traceback of every error, the user\'s too.')
_PROJECT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
USER_ERRORS = (OSError, ValueError, UserError)
_CONFIG_FAILURES = ('Configuration is not available because of an earlier failure to load', 'Failed loading config')


def _raised_by_project(error: BaseException) -> bool:
  """Whether the innermost Python frame of `error`'s traceback is the project's own code, not a library's. Frames
  of the standard library's frozen modules (`<frozen os>`: os.makedirs, ...) are passed over: such an error is
  the caller's."""
  frame, innermost = error.__traceback__, None
  while frame is not None:
    if not frame.tb_frame.f_code.co_filename.startswith('<'):
      innermost = frame
    frame = frame.tb_next
  if innermost is None:
    return False
  path = os.path.abspath(innermost.tb_frame.f_code.co_filename)
  return path.startswith(_PROJECT + os.sep) and 'site-packages' not in path


def message(error: BaseException) -> str | None:
  """The one line to print for a user error, or None for a bug."""
  text = str(error).strip()
  if isinstance(error, OSError) and text.startswith(_CONFIG_FAILURES):
    # ml_collections' message spans lines; its last names the file and the reason.
    return f'--config: cannot load the config file: {text.splitlines()[-1].strip()}'
  if isinstance(error, USER_ERRORS) and _raised_by_project(error):
    return text.splitlines()[0] if text else type(error).__name__
  return None


def run(main, program: str) -> None:
  """app.run(main), with user errors as one line (see the module docstring); a command line that sets a config
  field under a name it no longer has is refused first, with the new name (config.RENAMED)."""
  line = renamed_in_argv(sys.argv[1:])
  if line:
    sys.exit(f'{program}: {line}')
  def guarded(argv):
    try:
      return main(argv)
    except USER_ERRORS as error:
      line = None if _VERBOSE.value else message(error)
      if line is None:
        raise
      if getattr(error, 'exits_at_once', False):
        _exit_at_once(f'{program}: {line}')
      sys.exit(f'{program}: {line}')
  app.run(guarded)


def _exit_at_once(line: str) -> None:
  """Prints `line` to stderr as the last thing the process writes and ends it with status 1 (os._exit: no
  thread runs on, no atexit handler or finaliser prints after it). The caller's finally blocks have run."""
  # Threads still running (orbax's, finishing the failed save's other writes) may log while the line goes out:
  # logging is switched off and its handlers held first, so that nothing they log lands after it.
  logging.disable(logging.CRITICAL)
  for handler in logging.getLogger().handlers:
    handler.acquire()
  sys.stdout.flush()
  sys.stderr.write(line + '\n')
  sys.stderr.flush()
  os._exit(1)  # pylint: disable=protected-access

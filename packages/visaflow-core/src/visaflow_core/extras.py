"""`MissingExtraError`: an optional dependency is not installed; the message names the extra (or route) that
installs it, e.g. "the sam segmenter needs segment-anything: pip install 'visaflow-ground[sam]'".

An ImportError, so `except ImportError` keeps working; the CLI prints its message as the whole story.
"""

from __future__ import annotations


class MissingExtraError(ImportError):
    """A plugin or env needs a package that an extra of its distribution installs."""

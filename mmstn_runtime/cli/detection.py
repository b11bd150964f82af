"""The detection options shared by ``fit``, ``detect``, ``normalize`` and ``average``, and the
detector they make (dlib, the optional extra ``mmstn[detect]``)."""
from __future__ import annotations

import click

from mmstn_runtime.fitting.detect import DEFAULT_MIN_SCORE, VERIFY_BELOW

__all__ = ["detection_options", "detector_factory"]


def detection_options(command):
    """``--min-score``, ``--no-verify`` and ``--upsample`` on ``command`` (as ``min_score``,
    ``verify``, ``upsample``)."""
    command = click.option(
        "--upsample", default=0, show_default=True,
        help="Upsample the photo before detection (finds smaller faces, slower).")(command)
    command = click.option(
        "--verify/--no-verify", default=True, show_default=True,
        help=f"Check each face scoring below {VERIFY_BELOW} with dlib's CNN face detector "
             f"and drop it where that finds no face (drops false detections no score "
             f"threshold separates; about 0.3 s a checked face).")(command)
    command = click.option(
        "--min-score", default=DEFAULT_MIN_SCORE, show_default=True, type=float,
        help="The lowest detection score kept (dlib's HOG detector; lower finds more faces, and "
             "more false ones). Every output records each face's score.")(command)
    return command


def detector_factory(upsample: int = 0, min_score: float = DEFAULT_MIN_SCORE, verify: bool = True):
    """A ``() -> FaceDetector`` (made when first needed) whose missing extra becomes a
    one-line error."""
    def make():
        from mmstn_runtime.fitting.detect import DetectionUnavailable, FaceDetector
        try:
            return FaceDetector(upsample, min_score, verify)
        except DetectionUnavailable as e:
            raise click.ClickException(str(e)) from None
    return make

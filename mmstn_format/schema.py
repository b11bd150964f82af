"""The geometry-image model file's identity (docs/model-format.md): the root attribute
``format`` and the major ``format_version`` a reader accepts. The writer (mmstn_assets) and
the reader (mmstn_runtime.core.model) both take them from here."""

#: root attribute ``format`` of a model file
MODEL_FORMAT = "mmstn-geometry-image"
#: ``format_version`` the writer stores; readers accept this major version
MODEL_FORMAT_VERSION = 1
#: root attribute ``units``: every length of the file (mean, basis, source vertices)
MODEL_UNITS = "mm"

__all__ = ["MODEL_FORMAT", "MODEL_FORMAT_VERSION", "MODEL_UNITS"]

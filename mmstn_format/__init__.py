"""mmstn_format: what the asset builder (mmstn_assets) and the runtime (mmstn_runtime) share
about files, and nothing else: the model file's schema constants (:mod:`.schema`), the safe
HDF5 checks (:mod:`.safe_hdf5`: no links, virtual datasets or external storage; dataset
checksums), the value ranges both readers check (:mod:`.ranges`) and atomic writes (:mod:`.atomic`: a temporary sibling, then a rename).

It imports neither torch nor either of the two packages, so the offline producer and the
PyTorch consumer depend on this contract, not on each other.
"""

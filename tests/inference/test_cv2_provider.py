"""The environment: exactly one installed distribution provides the ``cv2`` package.

opencv-python and opencv-python-headless both install into the same ``cv2/`` folder, file by file, so with both
present ``import cv2`` loads a mix of whichever was installed last, and uninstalling either breaks the other.
The core depends on the headless one; MAVProxy (dev extra) pulls in opencv-python, which ``make setup`` removes.
"""
from importlib.metadata import distributions


def test_exactly_one_distribution_provides_cv2():
    providers = set()
    for dist in distributions():
        if any(f.parts[:1] == ("cv2",) for f in dist.files or ()):
            providers.add(dist.metadata["Name"])
    assert len(providers) == 1, (f"cv2 is provided by {sorted(providers)}: keep opencv-python-headless alone, as "
                                 "make setup does: pip uninstall -y opencv-python && pip install --force-reinstall "
                                 "--no-deps opencv-python-headless==<its version>")

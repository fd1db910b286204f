"""``python -m fiducial_ins_ros.detection_worker FD``: one detection worker, serving the socket
FD (:func:`.process.serve`)."""
import sys

from .process import serve

sys.exit(serve(int(sys.argv[1])))

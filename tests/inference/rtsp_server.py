"""GStreamer's RTSP server (gst-rtsp-server 1.22, Debian's gir1.2-gst-rtsp-server-1.0) for the camera tests.

Run by Debian's own Python, which has the GObject bindings (python3-gi), not by the project's venvs:

    /usr/bin/python3 tests/inference/rtsp_server.py PORT MOUNT 'LAUNCH'

serves the gst-launch pipeline LAUNCH (its payloader named pay0) at rtsp://127.0.0.1:PORT/MOUNT, one
pipeline shared by every client, prints "ready PORT" (PORT 0: the one bound) once it listens and runs until
it is killed. `make streams` installs what it needs.
"""
import sys

import gi

gi.require_version("Gst", "1.0")
gi.require_version("GstRtspServer", "1.0")
from gi.repository import GLib, Gst, GstRtspServer  # noqa: E402 - after require_version, as gi wants


def main() -> int:
    port, mount, launch = sys.argv[1], sys.argv[2], sys.argv[3]
    Gst.init(None)
    server = GstRtspServer.RTSPServer()
    server.set_address("127.0.0.1")
    server.set_service(port)
    factory = GstRtspServer.RTSPMediaFactory()
    factory.set_launch(launch)
    factory.set_shared(True)
    server.get_mount_points().add_factory("/" + mount.lstrip("/"), factory)
    if server.attach(None) == 0:
        print(f"rtsp_server: cannot listen on 127.0.0.1:{port}", file=sys.stderr)
        return 1
    print("ready", server.get_bound_port(), flush=True)
    GLib.MainLoop().run()
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The browser view (DESIGN.md section 10): ``positioner view`` shows the running rig, or a
recording, in a web page.

The page is served here and needs nothing from the internet: a panel of text (the numbers of
the six axes, the Hall decoder's section, loop timing, nodes, events: what a person watching the
rig reads, and what a test in a browser can check) above Rerun's web viewer, which rerun-sdk
serves from this machine and which plots the same data over time (setpoint, estimate, truth and
their error per axis, the platen over the magnet matrix).

- ``live``: a read-only monitor (``nodes.monitor``) on the bus, decimated to the page's rate,
  and its samples streamed into a Rerun relay;
- ``player``: a recording with a play clock and a time slider, the whole file in the relay;
- ``server``: the HTTP server: the page, its status as JSON, and the Rerun viewer and relay
  behind one port (so one login guards them when the page is served beyond loopback).
"""

# Debian's chromium, headless, as the tests and the benchmark drive it (playwright's
# ``executable_path``): WebGL through the software rasterizer (WebGPU under swiftshader crashes
# the viewer: a 32 MiB buffer is refused), the page composited in software, not through that
# rasterizer (which drew every frame whole: 47 % of a core for the status page at 20 updates/s,
# in chromium's GPU process at nice -8, ahead of the view, the router and the logger; 4 %
# without, measured 2026-12-20), and none of Chromium's background connections, which a closed
# network refuses anyway. As root add --no-sandbox.
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-gpu-compositing",
                 "--disable-background-networking", "--disable-component-update",
                 "--disable-sync", "--no-first-run")

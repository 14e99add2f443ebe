"""
The live view: what Foxglove shows of a running graph or a replayed bag (no ROS).

:mod:`.scene` builds the frames, the 3-D scene and the plot messages from the contract's
messages as numbers (numpy only); :mod:`.server` publishes them through ``foxglove-sdk`` (the
``view`` extra, imported only there) on a WebSocket server and, optionally, to an MCAP file;
:mod:`.config` holds the view's settings.  The ``visualizer`` node (``nodes/visualizer.py``) and
``replay --view`` feed the same :class:`~insar_metrology.view.scene.ViewModel`.
"""

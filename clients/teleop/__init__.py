"""``homer teleop``: TidyBot++'s phone teleoperation (WebXR over Socket.IO) driving the simulator, recording demonstrations.

``messages`` parses the page's Socket.IO messages, ``mapping`` turns them into targets as
TidyBot++'s server does, ``sink`` steps the simulator, ``session`` runs the 10 Hz loop and
records episodes, ``server`` serves the page and the Socket.IO endpoint, ``cli`` is the command.
"""

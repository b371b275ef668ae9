"""Recording the mesh into MCAP files and replaying them (``ubswarm record`` / ``ubswarm replay``).

:mod:`.format` is the file layout (writer and reader), :mod:`.recorder` the live
side (a session's subscriptions into a writer), :mod:`.replay` the way back.
"""

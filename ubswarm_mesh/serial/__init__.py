"""The serial bridge: Arduino-class boards running the ubswarm firmware, behind the HAL.

* :mod:`.codes`     wire codes, generated from ``firmware/protocol.def``
* :mod:`.protocol`  typed message bodies (pure)
* :mod:`.framing`   COBS + CRC-16 frames and the never-raising :class:`.framing.FrameDecoder` (pure)
* :mod:`.link`      a board link: port by URL, reader thread, request/response, reconnect
* :mod:`.hal`       :class:`.hal.SerialHal`, the ``serial`` HAL backend
"""

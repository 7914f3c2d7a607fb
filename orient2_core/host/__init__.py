"""Layer 6, the host: any basestation through pyserial (``port`` takes it exclusively, ``network`` speaks to it),
the capture engine that turns frames into a take (``capture``), capture sources (``source``: a basestation or a VMC
sender, ``vmc``), the sensor calibration procedure (``calibration``) and the frame-plugin seam (``plugins``). Of
the link it uses only ``link.protocol`` and nothing of the device layer, so hardware and emulator look the same."""

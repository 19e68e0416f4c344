"""Emulated devices for ``--device sim``: the real drivers run against them unchanged.

``modulation``        the modulation unit: parses the ASCII protocol, tracks frequency, phase
                      word and shutter; reached through the pyserial URL ``nlosmod://<name>``
                      (handler module ``protocol_nlosmod``)
``camera``            a pyusb backend (``usb.backend.IBackend``) emulating a camera that
                      speaks nlospipe's camera protocol v1
``sources``           what the emulated sensor sees: a rendered hidden scene, or the directly
                      lit calibration patch, for the unit's current frequency, phase and shutter
``faults``            fault injection: serial timeout, port absent, USB disconnect, camera
                      absent, short frame, corrupt header, read timeout, outlier frame
``bench``             both emulators wired together for one rig
"""

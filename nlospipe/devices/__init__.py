"""Device drivers: the modulation source (serial), the ToF camera (USB), and their emulators.

``modulation``  the modulation control unit of the Diffuse Mirrors rig over pyserial (its
                published ASCII protocol, ``../shared/REFERENCE.md``)
``camera``      a ToF camera behind a generic USB bridge over pyusb (nlospipe's own documented
                frame and control protocol, ``docs/devices.md``)
``profiles``    device profiles (``calib/devices/*.toml``): ports, ids, timeouts, limits
``emulators``   a pyserial URL handler emulating the unit and a pyusb backend emulating the
                camera with frames from the simulator; ``--device sim`` runs the same drivers
                against them

Nothing here imports the solver stack; the emulators import the simulator lazily.
"""

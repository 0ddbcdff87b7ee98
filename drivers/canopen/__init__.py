"""CANopen (CiA 301) master for the rig's CAN nodes: CiA 408 servo valve, CiA 404 sensors.

:mod:`drivers.canopen.protocol` holds the profile both bus ends share (COB-IDs, PDO layouts,
the valve state machine); :mod:`drivers.canopen.master` is the driver.  The third-party
``canopen`` library (imported as ``canopen``, absolute import) is used for the start-up SDO
path only.
"""

"""The CAN DAQ board: its protocol (``protocol``) and DBC file; the driver is next."""

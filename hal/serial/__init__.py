"""The serial DAQ board: its wire protocol (``protocol``). The driver behind ``hal.base.Board``
and the board emulator are issue 11's next steps."""

"""Publishing targets to the cell: the Modbus register map v1, the PLC handshake and the Modbus server."""

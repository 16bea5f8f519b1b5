"""CANopen: CiA 402 servo drives (the profile of a Maxon EPOS4) as the actuated mode's drives
(``cia402.CanopenDrives``), and ``cia402.eds``, the object dictionary they and the simulator's drives
(``simulated_hw.canopen_drives``) share."""

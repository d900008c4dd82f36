"""The lkfmu harness: co-simulation master, CAN nodes, run recording and the command line."""

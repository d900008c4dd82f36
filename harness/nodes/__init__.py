"""The controller and the rig as separate bus nodes (hardware-in-the-loop): `ecu`, `plant`, and
`launcher` (`lkfmu run --nodes`), each on its own real-time clock (`clock`) and bus connection
(`bus`)."""

"""The CAN side: the DBC's frames with AUTOSAR E2E protection (and opt-in SecOC authentication of
the commands), the controller, actuator and
vehicle nodes, fault injection, and the frame logs (candump .log and Vector .asc)."""

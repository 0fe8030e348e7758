"""The tandem MAVLink dialect: `tandem.xml`, the module mavgen generates from it
(`tandem_mavlink`, checked in; regenerate with `python -m tandem.comms.dialect.generate`).

Message ids 61000 (TANDEM_QUAD_STATE) and 61001 (TANDEM_UGV_STATE); the fast framing
of both is in `tandem.comms.mavframe` (`pack_states`, `parse_states`).
"""

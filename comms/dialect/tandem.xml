<?xml version="1.0"?>
<mavlink>
  <!--
    tandem.xml: the MAVLink dialect for what the quadrotor and the UGV tell each other
    over the radio (project "tandem"; the radio delays every frame by a constant tau).

    Message id range: tandem uses 61000 - 61099 (61000 - 61002 so far).
    Source for the rules: the MAVLink developer guide, "How to Define MAVLink Messages &
    Enums", section "Message Id Ranges" (https://mavlink.io/en/guide/define_xml_element.html#message_id_ranges):
    for MAVLink 2 each public dialect is allocated a range (common.xml 300 - 10000,
    uAvionix.xml 10001 - 10999, ardupilotmega.xml 11000 - 11999, icarous.xml 42000 - 42999,
    "a more complete list is provided in the comments in all.xml"); "For private dialects,
    you can use whatever range you like"; and no new messages in the MAVLink 1 range 0 - 255.
    MAVLink documents no range reserved for private use, so this one was chosen clear of every
    range listed in mavlink/mavlink message_definitions/v1.0/all.xml (commit de1e078, 2026):
    ASLUAV 8000-8999, Herelink 50000-50099, ras_a 51000-51999, csAirLink 52000-52099,
    reserved 52100-52499, marsh 52500-52599, stemstudios 52600-52609, reserved 53000-53999,
    storm32 60000-60049, AVSSUAS 60050-60099, and of the ranges all.xml says it will allocate
    next (52610 - 52999, then 54000 - 60000); no message of that repository uses an id above
    60099. It stays below 65536 so that 16-bit message-id fields (MESSAGE_INTERVAL.message_id)
    can name these messages.

    Frame of every state field: the paper's inertial frame (x, y horizontal, z up; not NED).
    State fields are double so that a sample crosses the radio bit-exactly.
    MAVLink 2 reorders fields by size on the wire (CRC_EXTRA is computed from this order).
  -->
  <include>common.xml</include>
  <messages>
    <message id="61000" name="TANDEM_QUAD_STATE">
      <description>Quadrotor to UGV, once per control step: the quadrotor's flat outputs x and y with their first three time derivatives, and its height, as used by the UGV's half of the delayed joint law. Inertial frame of the paper (x, y horizontal, z up).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the sample (not wall clock), microseconds.</field>
      <field type="uint32_t" name="seq">The sender's control step index j; the sample's stamp is seq * dt_control (s). Dimensionless.</field>
      <field type="double" name="x" units="m">Position x, inertial frame, m.</field>
      <field type="double" name="vx" units="m/s">Velocity dx/dt, inertial frame, m/s.</field>
      <field type="double" name="ax" units="m/s/s">Acceleration d2x/dt2, inertial frame, m/s^2.</field>
      <field type="double" name="jx" units="m/s/s/s">Jerk d3x/dt3, inertial frame, m/s^3.</field>
      <field type="double" name="y" units="m">Position y, inertial frame, m.</field>
      <field type="double" name="vy" units="m/s">Velocity dy/dt, inertial frame, m/s.</field>
      <field type="double" name="ay" units="m/s/s">Acceleration d2y/dt2, inertial frame, m/s^2.</field>
      <field type="double" name="jy" units="m/s/s/s">Jerk d3y/dt3, inertial frame, m/s^3.</field>
      <field type="double" name="z" units="m">Height z, inertial frame (z up, positive above the ground), m.</field>
      <field type="uint8_t" name="landed">1 once the quadrotor is on the UGV's deck, else 0. Dimensionless.</field>
    </message>
    <message id="61001" name="TANDEM_UGV_STATE">
      <description>UGV to quadrotor, once per control step: the UGV's measured pose and the velocity it commands, as used by the quadrotor's half of the delayed joint law. Inertial frame of the paper (x, y horizontal, z up).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the sample (not wall clock), microseconds.</field>
      <field type="uint32_t" name="seq">The sender's control step index j; the sample's stamp is seq * dt_control (s). Dimensionless.</field>
      <field type="double" name="X" units="m">Position X of the UGV's centre of mass, inertial frame, m.</field>
      <field type="double" name="Y" units="m">Position Y of the UGV's centre of mass, inertial frame, m.</field>
      <field type="double" name="heading" units="rad">Heading theta: angle from the inertial frame's x axis to the UGV body frame's forward axis, counter-clockwise seen from above (positive about z up), rad.</field>
      <field type="double" name="vbar_x" units="m/s">Linearized velocity command vbar_x of the UGV law (dX/dt = vbar_x), inertial frame, m/s.</field>
      <field type="double" name="vbar_y" units="m/s">Linearized velocity command vbar_y of the UGV law (dY/dt = vbar_y), inertial frame, m/s.</field>
    </message>
    <message id="61002" name="TANDEM_RADIO_SLOT">
      <description>Radio to a receiving controller, in lockstep runs with radio impairments only: closes the receiver's control step seq. The sender's samples sent since the previous slot frame (late ones first, then the sample stamped (seq - N) * dt_control unless it is lost or late; N = tau in control steps) are the ones delivered at step seq; the receiver may be steps behind and files them under seq. Without impairments no slot frame is sent: the sample stamped (seq - N) * dt_control itself is step seq's. System id: the sender's; component id 68 (MAV_COMP_ID_TELEMETRY_RADIO).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the receiver's control step seq (seq * dt_control), microseconds.</field>
      <field type="uint32_t" name="seq">The receiver's control step this frame closes. Dimensionless.</field>
      <field type="uint8_t" name="status">What became of the sample stamped (seq - N) * dt_control: 0 delivered at step seq (it precedes this frame), 1 late (delivered at a later step), 2 dropped (random loss), 3 lost in an outage. Dimensionless.</field>
    </message>
  </messages>
</mavlink>

<?xml version="1.0"?>
<!--
  TRMS (twin rotor MIMO system) hardware-in-the-loop dialect, MAVLink 2 only.
  The rig (or the virtual rig, sim.rig) sends TRMS_SENSOR at its sample rate; the HIL
  service answers every sensor frame with one TRMS_ACTUATOR. Everything else uses the
  standard messages of common.xml: HEARTBEAT (1 Hz both ways), COMMAND_LONG
  MAV_CMD_COMPONENT_ARM_DISARM + COMMAND_ACK, PARAM_*, STATUSTEXT.
  Wire units are integers (urad, urad/s, mrad/s, mV); SI conversion lives in
  firmware_iface/units.py. common.xml, standard.xml and minimal.xml beside this file are
  copies of pymavlink 2.4.50's message definitions, pinned so the CRC extras never move.
-->
<mavlink>
  <include>common.xml</include>
  <version>1</version>
  <dialect>42</dialect>
  <enums>
    <enum name="TRMS_STATUS" bitmask="true">
      <description>Rig status bits carried in TRMS_SENSOR.status and in HEARTBEAT.custom_mode.</description>
      <entry value="1" name="TRMS_STATUS_ARMED"><description>Rig is armed: non-zero actuator commands are applied.</description></entry>
      <entry value="2" name="TRMS_STATUS_MOTOR_CUT_TIMEOUT"><description>Motors cut (u = 0): no actuator frame within the command timeout.</description></entry>
      <entry value="4" name="TRMS_STATUS_FAULT"><description>Rig fault (sensor or drive); motors cut.</description></entry>
      <entry value="8" name="TRMS_STATUS_SATURATED"><description>Last applied command was clipped to the voltage limit.</description></entry>
      <entry value="16" name="TRMS_STATUS_LOCKSTEP"><description>Rig is paced in lockstep: one control period per actuator frame.</description></entry>
      <entry value="32" name="TRMS_STATUS_SENSOR_DROPOUT"><description>Sensor dropout in progress (frames were withheld).</description></entry>
      <entry value="64" name="TRMS_STATUS_HEARTBEAT_LOST"><description>No heartbeat from the host within the heartbeat timeout.</description></entry>
      <entry value="128" name="TRMS_STATUS_COMMAND_REFUSED"><description>A non-zero command arrived while disarmed and was refused (u = 0).</description></entry>
    </enum>
    <enum name="TRMS_MODE" bitmask="true">
      <description>Host mode bits carried in TRMS_ACTUATOR.flags.</description>
      <entry value="1" name="TRMS_MODE_ARMED"><description>Host considers the rig armed.</description></entry>
      <entry value="2" name="TRMS_MODE_RUNNING"><description>Closed loop running: the command comes from the controller.</description></entry>
      <entry value="4" name="TRMS_MODE_FAILSAFE"><description>Host is in failsafe (latched): the command is the safe command.</description></entry>
    </enum>
  </enums>
  <messages>
    <message id="42100" name="TRMS_SENSOR">
      <description>One sample of the rig: angles, rates, rotor speeds, status. Sent by the rig at its sample rate.</description>
      <field type="uint32_t" name="seq">Sensor sequence number, +1 per sample, wraps at 2^32.</field>
      <field type="uint64_t" name="time_us" units="us">Rig time since rig start.</field>
      <field type="int32_t" name="pitch">Pitch angle theta [urad], range +-8388607 urad.</field>
      <field type="int32_t" name="yaw">Yaw angle phi [urad], range +-8388607 urad.</field>
      <field type="int32_t" name="pitch_rate">Pitch rate [urad/s], range +-32767000 urad/s.</field>
      <field type="int32_t" name="yaw_rate">Yaw rate [urad/s], range +-32767000 urad/s.</field>
      <field type="int32_t" name="main_rotor" units="mrad/s">Main rotor speed, range +-1023500 mrad/s.</field>
      <field type="int32_t" name="tail_rotor" units="mrad/s">Tail rotor speed, range +-1023500 mrad/s.</field>
      <field type="uint16_t" name="status" enum="TRMS_STATUS" display="bitmask">Rig status bits.</field>
    </message>
    <message id="42101" name="TRMS_ACTUATOR">
      <description>Motor voltage command from the host, one per sensor frame.</description>
      <field type="uint8_t" name="target_system">Rig system id (0: broadcast).</field>
      <field type="uint8_t" name="target_component">Rig component id (0: broadcast).</field>
      <field type="uint32_t" name="seq">Actuator sequence number, +1 per command, wraps at 2^32.</field>
      <field type="uint32_t" name="sensor_seq">Echo of the seq of the last TRMS_SENSOR used to compute this command.</field>
      <field type="int16_t" name="u1" units="mV">Main motor voltage, range +-8191 mV.</field>
      <field type="int16_t" name="u2" units="mV">Tail motor voltage, range +-8191 mV.</field>
      <field type="uint8_t" name="flags" enum="TRMS_MODE" display="bitmask">Host mode bits.</field>
    </message>
  </messages>
</mavlink>

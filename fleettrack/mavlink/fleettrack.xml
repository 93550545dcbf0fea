<?xml version="1.0"?>
<!--
  fleettrack MAVLink dialect: what no standard message carries for decentralized
  target tracking (neighbour estimates with full covariance, FDI verdicts, ground
  truth, fault labels, link drops, health counters, live fault commands).

  Message ids 42100..42119 are reserved for this dialect (42100..42108 and 42110 used);
  they collide with no message of common.xml nor of any dialect shipped with
  pymavlink 2.4.50. PROTOCOL_VERSION (300) is MAVLink's own (minimal.xml upstream),
  missing from the message definitions pymavlink ships: defined here as upstream
  defines it, field for field, so its CRC extra is the standard one (217). Regenerate the Python module with
  `python -m fleettrack.mavlink.regenerate` (or `make dialect`).

  Positions are in the run's local ENU frame around the home point carried by
  FLEET_TRUTH (east, north, up), metres; times are the simulation clock.
-->
<mavlink>
  <include>common.xml</include>
  <enums>
    <enum name="FLEETTRACK_FAULT_KIND">
      <description>What a verdict, fault label or fault command is about. Same values as the core's FaultKind.</description>
      <entry value="1" name="FLEETTRACK_FAULT_KIND_LOC">
        <description>Line of communication: the follower receives no target observations.</description>
      </entry>
      <entry value="2" name="FLEETTRACK_FAULT_KIND_CN">
        <description>Communication with a neighbour: the link from the peer follower is cut.</description>
      </entry>
      <entry value="3" name="FLEETTRACK_FAULT_KIND_SENSOR">
        <description>The follower's own observations are wrong (bias, drift, stuck value, noise burst, spikes).</description>
      </entry>
      <entry value="4" name="FLEETTRACK_FAULT_KIND_INTERMITTENT">
        <description>Observations are lost at random (Bernoulli or Gilbert-Elliott bursts).</description>
      </entry>
      <entry value="5" name="FLEETTRACK_FAULT_KIND_PROCESS">
        <description>A process died or restarted.</description>
      </entry>
      <entry value="6" name="FLEETTRACK_FAULT_KIND_TRACK">
        <description>Lost track: the follower's estimate no longer explained its observations (which agree with its neighbours'); it re-initialised from them.</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_VERDICT_STATE">
      <description>Whether an FDI verdict raises or clears an alarm.</description>
      <entry value="1" name="FLEETTRACK_VERDICT_STATE_DETECTED">
        <description>The fault is detected (alarm onset).</description>
      </entry>
      <entry value="2" name="FLEETTRACK_VERDICT_STATE_CLEARED">
        <description>The fault is no longer detected; the source is taken back.</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_ESTIMATE_FLAGS" bitmask="true">
      <description>State of the follower's filter when it published an estimate.</description>
      <entry value="1" name="FLEETTRACK_ESTIMATE_FLAGS_OBSERVATION_USED">
        <description>The follower's own observation of this step was used in the update.</description>
      </entry>
      <entry value="2" name="FLEETTRACK_ESTIMATE_FLAGS_OBSERVATION_ISOLATED">
        <description>The follower's own observation was received but excluded by FDI (isolated).</description>
      </entry>
      <entry value="4" name="FLEETTRACK_ESTIMATE_FLAGS_LOC_ACTIVE">
        <description>LOC is detected: the follower tracks from its neighbours' estimates only.</description>
      </entry>
      <entry value="8" name="FLEETTRACK_ESTIMATE_FLAGS_CN_ACTIVE">
        <description>At least one neighbour link is declared cut.</description>
      </entry>
      <entry value="16" name="FLEETTRACK_ESTIMATE_FLAGS_NEIGHBOUR_ISOLATED">
        <description>At least one neighbour's estimate is excluded from fusion by FDI.</description>
      </entry>
      <entry value="32" name="FLEETTRACK_ESTIMATE_FLAGS_PREDICTION_ONLY">
        <description>No new information this step: the estimate is an open-loop prediction.</description>
      </entry>
      <entry value="64" name="FLEETTRACK_ESTIMATE_FLAGS_INFORMATION_FORM">
        <description>A consensus-round message in information form: x holds the information vector Y x and cov the information matrix Y (the inverse covariance of the contribution), as information-weighted consensus exchanges them.</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_FAULT_LABEL_STATE">
      <description>Whether a ground-truth fault label marks the start or the end of a fault.</description>
      <entry value="1" name="FLEETTRACK_FAULT_LABEL_STATE_START">
        <description>The fault starts at time_usec.</description>
      </entry>
      <entry value="2" name="FLEETTRACK_FAULT_LABEL_STATE_END">
        <description>The fault ends at time_usec.</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_FAULT_SOURCE">
      <description>Where an injected fault came from.</description>
      <entry value="1" name="FLEETTRACK_FAULT_SOURCE_SCHEDULED">
        <description>From the scenario's fault schedule.</description>
      </entry>
      <entry value="2" name="FLEETTRACK_FAULT_SOURCE_LIVE">
        <description>From a live fault command (FLEET_FAULT_COMMAND).</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_DROP_REASON">
      <description>Why the link emulator dropped a message.</description>
      <entry value="1" name="FLEETTRACK_DROP_REASON_CN">
        <description>The link between the two followers is cut (CN fault).</description>
      </entry>
      <entry value="2" name="FLEETTRACK_DROP_REASON_LOSS">
        <description>Random (Bernoulli) loss.</description>
      </entry>
      <entry value="3" name="FLEETTRACK_DROP_REASON_LOC">
        <description>The destination follower has lost its line of communication (LOC fault).</description>
      </entry>
      <entry value="4" name="FLEETTRACK_DROP_REASON_BURST">
        <description>Burst loss (Gilbert-Elliott bad state).</description>
      </entry>
      <entry value="5" name="FLEETTRACK_DROP_REASON_QUEUE">
        <description>The link's queue was full.</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_LINKS_FLAGS" bitmask="true">
      <description>About the simulator that sent a FLEET_LINKS.</description>
      <entry value="1" name="FLEETTRACK_LINKS_FLAGS_LOCKSTEP">
        <description>Its link hub keeps a lockstep barrier: a round's inputs all arrive, or a FLEET_SYNC says they will not, however long the machine takes; the follower's round timer only guards against a dead hub.</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_FAULT_ACTION">
      <description>What a live fault command asks for.</description>
      <entry value="1" name="FLEETTRACK_FAULT_ACTION_INJECT">
        <description>Start the fault.</description>
      </entry>
      <entry value="2" name="FLEETTRACK_FAULT_ACTION_CLEAR">
        <description>End the fault.</description>
      </entry>
    </enum>
    <enum name="FLEETTRACK_TRACK_FLAGS" bitmask="true">
      <description>About a track of a FLEET_TRACK.</description>
      <entry value="1" name="FLEETTRACK_TRACK_FLAGS_CONFIRMED">
        <description>The track is confirmed.</description>
      </entry>
      <entry value="2" name="FLEETTRACK_TRACK_FLAGS_DETECTION">
        <description>The detection field holds the sender's own detection on it.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="300" name="PROTOCOL_VERSION">
      <description>Version and capability of protocol version. This message can be requested with MAV_CMD_REQUEST_MESSAGE and is used as part of the handshaking to establish which MAVLink version should be used on the network. Every node should respond to a request for PROTOCOL_VERSION to enable the handshaking. Library implementers should consider adding this into the default decoding state machine to allow the protocol core to respond directly.</description>
      <field type="uint16_t" name="version">Currently active MAVLink version number * 100: v1.0 is 100, v2.0 is 200, etc.</field>
      <field type="uint16_t" name="min_version">Minimum MAVLink version supported</field>
      <field type="uint16_t" name="max_version">Maximum MAVLink version supported (set to the same value as version by default)</field>
      <field type="uint8_t[8]" name="spec_version_hash">The first 8 bytes (not characters printed in hex!) of the git hash.</field>
      <field type="uint8_t[8]" name="library_version_hash">The first 8 bytes (not characters printed in hex!) of the git hash.</field>
    </message>
    <message id="42100" name="FLEET_ESTIMATE">
      <description>A follower's target-state estimate with its full covariance: a consensus-round message to its neighbours, or the step's published final estimate. Doubles so that a re-run reproduces estimates exactly.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the filter step.</field>
      <field type="uint8_t" name="uav_id">Follower that computed the estimate (its MAVLink system id).</field>
      <field type="uint8_t" name="stage">0..254: consensus round of this step (with flag INFORMATION_FORM x and cov hold the information contribution Y x and Y; without it cov holds the inverse of Y); 255: the step's published final estimate (cov is the posterior covariance).</field>
      <field type="uint8_t" name="dim">State dimension: 2 (position east, north) or 4 (constant velocity: east, north, v_east, v_north).</field>
      <field type="uint8_t" name="flags" enum="FLEETTRACK_ESTIMATE_FLAGS" display="bitmask">State of the follower's filter.</field>
      <field type="double[4]" name="x">State in the local ENU frame: east [m], north [m], v_east [m/s], v_north [m/s]; entries beyond dim are 0.</field>
      <field type="double[10]" name="cov">Upper triangle of the 4x4 state covariance, row-major: (0,0) (0,1) (0,2) (0,3) (1,1) (1,2) (1,3) (2,2) (2,3) (3,3). For dim 2 only the first 3 entries are used, as the 2x2 upper triangle (0,0) (0,1) (1,1); the rest are 0.</field>
    </message>
    <message id="42101" name="FLEET_VERDICT">
      <description>A fault detection and isolation decision of one follower.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the decision.</field>
      <field type="uint8_t" name="reporter">Follower that took the decision.</field>
      <field type="uint8_t" name="kind" enum="FLEETTRACK_FAULT_KIND">Kind of fault.</field>
      <field type="uint8_t" name="state" enum="FLEETTRACK_VERDICT_STATE">Alarm raised or cleared.</field>
      <field type="uint8_t" name="subject">Follower the fault is attributed to (for LOC, SENSOR and CN: the reporter itself).</field>
      <field type="uint8_t" name="peer">For CN: the neighbour no longer heard; 0 otherwise.</field>
      <field type="float" name="statistic">Test statistic that triggered the decision (0 for timeouts).</field>
    </message>
    <message id="42102" name="FLEET_TRUTH">
      <description>Ground truth of the target, sent by the simulator and recorded in the tlog for scoring.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time.</field>
      <field type="double[4]" name="x">Target state in the local ENU frame: east [m], north [m], v_east [m/s], v_north [m/s].</field>
      <field type="int32_t" name="home_lat" units="degE7">Latitude (WGS84) of the home point, origin of the local ENU frame.</field>
      <field type="int32_t" name="home_lon" units="degE7">Longitude (WGS84) of the home point.</field>
      <field type="float" name="home_alt" units="m">Altitude (ellipsoid height used by the ENU conversion) of the home point.</field>
    </message>
    <message id="42103" name="FLEET_FAULT_LABEL">
      <description>Ground-truth label of an injected fault (start or end), recorded in the tlog for scoring FDI.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the fault's start or end.</field>
      <field type="uint16_t" name="fault_index">Index of the fault in the run (start and end of one fault share it).</field>
      <field type="uint8_t" name="kind" enum="FLEETTRACK_FAULT_KIND">Kind of fault.</field>
      <field type="uint8_t" name="state" enum="FLEETTRACK_FAULT_LABEL_STATE">Start or end.</field>
      <field type="uint8_t" name="uav">Follower affected.</field>
      <field type="uint8_t" name="peer">For CN: the other end of the cut link; 0 otherwise.</field>
      <field type="uint8_t" name="source" enum="FLEETTRACK_FAULT_SOURCE">Scheduled or live.</field>
      <field type="float" name="magnitude">Size of the fault in its own unit (bias [m], drift [m/s], loss probability, noise variance factor, ...); 0 if none.</field>
      <field type="char[24]" name="detail">Short free-text subtype, e.g. "bias", "drift", "stuck", "burst".</field>
    </message>
    <message id="42104" name="FLEET_DROP">
      <description>The link emulator dropped a follower-to-follower message.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the drop.</field>
      <field type="uint8_t" name="src">Sending system.</field>
      <field type="uint8_t" name="dst">Destination system.</field>
      <field type="uint32_t" name="msgid">MAVLink message id of the dropped message.</field>
      <field type="uint8_t" name="reason" enum="FLEETTRACK_DROP_REASON">Why it was dropped.</field>
      <field type="uint8_t" name="stage">FLEET_ESTIMATE stage of the dropped message (255 = final; 0 for other messages).</field>
    </message>
    <message id="42105" name="FLEET_COUNTERS">
      <description>A process's health counters (cumulative since the process started).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the report.</field>
      <field type="uint8_t" name="uav_id">Follower (system id) of the reporting process; the simulator's system id for the simulator.</field>
      <field type="uint32_t" name="received">Messages received and decoded.</field>
      <field type="uint32_t" name="dropped">Messages dropped (e.g. stale, or queue full).</field>
      <field type="uint32_t" name="rejected">Messages rejected: bad signature, unsigned, replayed, foreign system or bad value.</field>
      <field type="uint32_t" name="bad_crc">Frames with a wrong checksum.</field>
      <field type="uint32_t" name="unknown">Frames with an unknown message id.</field>
      <field type="uint32_t" name="published">Estimates published.</field>
    </message>
    <message id="42106" name="FLEET_FAULT_COMMAND">
      <description>A live fault command to the simulator (also recorded in the tlog).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time at which the command was issued.</field>
      <field type="uint8_t" name="action" enum="FLEETTRACK_FAULT_ACTION">Inject or clear.</field>
      <field type="uint8_t" name="kind" enum="FLEETTRACK_FAULT_KIND">Kind of fault.</field>
      <field type="uint8_t" name="uav">Follower affected.</field>
      <field type="uint8_t" name="peer">For CN: the other end of the link; 0 otherwise.</field>
      <field type="float" name="value_x">First fault parameter (e.g. bias east [m], loss probability); 0 if unused.</field>
      <field type="float" name="value_y">Second fault parameter (e.g. bias north [m]); 0 if unused.</field>
    </message>
    <message id="42107" name="FLEET_SYNC">
      <description>Lockstep simulation only: every message of this fusion stage of this step has been routed (delivered or dropped), so a follower waiting for a neighbour's message of this stage can stop waiting. Sent by the simulator's link hub; a real fleet has no such message and falls back on timeouts.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step.</field>
      <field type="uint8_t" name="stage">Fusion stage (0..254) that is complete.</field>
    </message>
    <message id="42108" name="FLEET_RELAY">
      <description>One part of a relay round message (fusion rule "relay"): the observations a follower knows from the last D + 1 steps and, per follower, the step through which it knows that follower's reports. A round message is cut into parts of at most 239 data bytes; a receiver (and the simulator's link hub) uses a message only once all its parts of (uav_id, time_usec, stage) are in. Data layout (little-endian, see fleettrack.mavlink.framing): part 0 begins with n_known uint8 lags of `known` (follower j's at index j - 1: the step is the message's step minus the lag; 255: none), then every part holds n_obs records of 18 bytes: step lag uint8 (from the message's step), source follower uint8, z_east, z_north [m], var_east, var_north [m^2] as float32.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the sender's step.</field>
      <field type="uint16_t" name="part">0-based index of this part.</field>
      <field type="uint16_t" name="parts">Number of parts of the round message (1..65535).</field>
      <field type="uint8_t" name="uav_id">Follower that sent the message (its MAVLink system id).</field>
      <field type="uint8_t" name="stage">Consensus round of this step (0..254).</field>
      <field type="uint8_t" name="n_known">Lags of `known` at the start of this part's data (part 0 only: the fleet size; 0 in the other parts).</field>
      <field type="uint8_t" name="n_obs">Observation records in this part's data.</field>
      <field type="uint8_t[239]" name="data">n_known known lags, then n_obs observation records; the rest is zero (MAVLink 2 drops trailing zeros on the wire).</field>
    </message>
    <message id="42111" name="FLEET_LAGSUM">
      <description>One part of a lagsum round message (fusion rule "lagsum"): per step of the last D + 1, the sender's own observation and its longest run of followers round the ring on each side, as information sums. A round message is cut into parts; a receiver uses a message only once all its parts of (uav_id, time_usec, stage) are in. Data (little-endian): in part 0, a layout byte for the whole message (bit 0: one variance for both axes; bit 1: the own observation folded into the runs' sums), then n_entries records, the first for the step first_lag steps before the message's step, each next one step older: right run length uint8, left run length uint8 (followers; 0: none), then the sums, the own observation's (not with bit 1), the right run's and the left run's: sum z_east/var_east [1/m], sum z_north/var_north [1/m], sum 1/var_east [1/m^2], sum 1/var_north [1/m^2] (not with bit 0: equal to the east one), float32 each. A record is 50, 38, 34 or 26 bytes (layouts 0..3); every part holds 3, 5, 5 or 7.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the sender's step.</field>
      <field type="uint16_t" name="part">0-based index of this part.</field>
      <field type="uint16_t" name="parts">Number of parts of the round message.</field>
      <field type="uint8_t" name="uav_id">Follower that sent the message (its MAVLink system id).</field>
      <field type="uint8_t" name="stage">Consensus round of this step (0..254).</field>
      <field type="uint8_t" name="first_lag">Steps before the message's step of this part's first entry.</field>
      <field type="uint8_t" name="n_entries">Entries in this part's data (at most what its layout holds).</field>
      <field type="uint8_t[200]" name="data">Part 0: the layout byte, then n_entries entries; other parts: n_entries entries; the rest is zero (MAVLink 2 drops trailing zeros on the wire).</field>
    </message>
    <message id="42110" name="FLEET_LINKS">
      <description>Range topology, simulation only: the links of one follower in force at this step, as its radio would report them. The simulator's link hub decides them from the autopilots' positions (followers within range whose link the scenario's slot graph holds) and sends each follower its own, just before the step's clock tick; the follower weighs its consensus (Metropolis-Hastings, from the degrees) and waits for these neighbours only.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the step.</field>
      <field type="uint8_t" name="uav_id">Follower the report is for (its MAVLink system id).</field>
      <field type="uint8_t" name="flags" enum="FLEETTRACK_LINKS_FLAGS" display="bitmask">About the simulator.</field>
      <field type="uint8_t" name="count">Neighbours in force (its degree this step), 0..32: the first count entries of the arrays are used, the rest are 0.</field>
      <field type="uint8_t[32]" name="neighbours">System ids of the neighbours in force.</field>
      <field type="uint8_t[32]" name="degrees">Each of those neighbours' own degree this step (same order).</field>
    </message>
    <message id="42114" name="FLEET_DETECTIONS">
      <description>Simulation: one part of a follower's scan of a multi-target scenario, the detections of one instant without identity (which target, or clutter, made each one is for the tracker to decide). A scan of more than 28 detections is cut into parts; a receiver uses a scan once all its parts of time_usec are in. An empty scan is one part of count 0. Sent by the simulator as the follower's sensor (system id the follower's, component the sensor's).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the scan.</field>
      <field type="uint8_t" name="part">0-based index of this part.</field>
      <field type="uint8_t" name="parts">Number of parts of the scan (1..255).</field>
      <field type="uint8_t" name="count">Detections in this part (0..28): the first count entries of the arrays are used, the rest are 0.</field>
      <field type="float" name="variance" units="m^2">Position noise variance of every detection, per axis.</field>
      <field type="float[28]" name="east" units="m">East of each detection in the local ENU frame.</field>
      <field type="float[28]" name="north" units="m">North of each detection in the local ENU frame.</field>
    </message>
    <message id="42115" name="FLEET_TARGET_TRUTH">
      <description>Simulation, the record only: one target of a multi-target scenario at one step, with its id, as the simulator moves it. One message per target present at the step; a target absent (not born, or dead) has none.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time.</field>
      <field type="double[4]" name="x">Target state in the local ENU frame: east [m], north [m], v_east [m/s], v_north [m/s].</field>
      <field type="uint16_t" name="target_id">The target's id (0-based, its place in the scenario).</field>
    </message>
    <message id="42116" name="FLEET_TRACK">
      <description>One part of a follower's track-set message of a multi-target scenario: one track per part. Stages 0..254 are the consensus rounds of the fusion of tracks (info, weight, support: the consensus state; x, cov: the estimate the track is associated by); stage 255 is the step's published picture, the fused confirmed tracks under their fleet ids (x, cov: the fused estimate; the consensus fields are 0). A receiver (and the simulator's link hub) uses a message once all its parts of (uav_id, time_usec, stage) are in. An empty set is one part with n_entries 0.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the sender's step.</field>
      <field type="uint16_t" name="part">0-based index of this part.</field>
      <field type="uint16_t" name="parts">Number of parts of the message (1..65535).</field>
      <field type="uint8_t" name="uav_id">Follower that sent the message (its MAVLink system id).</field>
      <field type="uint8_t" name="stage">Consensus round of this step (0..254), or 255: the published fused tracks.</field>
      <field type="uint8_t" name="n_entries">Tracks in this part: 0 (an empty set) or 1.</field>
      <field type="uint8_t" name="label_uav">The follower that first sent this entry this step (rounds only).</field>
      <field type="uint16_t" name="label_index">Its index at that follower (rounds only).</field>
      <field type="uint32_t" name="fleet_id">The track's fleet id.</field>
      <field type="uint8_t" name="flags" enum="FLEETTRACK_TRACK_FLAGS" display="bitmask">About the track.</field>
      <field type="double" name="since_s" units="s">When the fleet id was first confirmed; -1: not yet.</field>
      <field type="double" name="weight">Consensus weight (rounds only).</field>
      <field type="double" name="support">Consensus share of the fleet that detected the track this step.</field>
      <field type="double[14]" name="info">Packed information contribution: the information vector (4), then the upper triangle of the information matrix, row-major (10) (rounds only).</field>
      <field type="double[4]" name="x">State in the local ENU frame: east [m], north [m], v_east [m/s], v_north [m/s].</field>
      <field type="float[10]" name="cov">Upper triangle of the state covariance, row-major, as FLEET_ESTIMATE's.</field>
      <field type="float[5]" name="detection">The sender's own detection on this track in round 0 (flag DETECTION): east, north [m], R_ee, R_en, R_nn [m^2]; 0 otherwise.</field>
    </message>
    <message id="42117" name="FLEET_ESTIMATE_PACKED">
      <description>FLEET_ESTIMATE in fewer bytes (scenario key fusion.encoding): the same estimate with its numbers packed in data, rounded; the receiver inflates the covariance to cover the rounding (fleettrack.core.encoding). An information-form message (flag INFORMATION_FORM) carries the state x = Y^-1 y and the information matrix Y; any other, x and the covariance P. Data layout (little-endian, fleettrack.mavlink.encoding): encoding 1 (float32): dim state entries then the dim (dim + 1) / 2 entries of the matrix's upper triangle (row-major), float32. Encoding 2 (float16): the state's block exponent int8, the matrix's int8, then the state entries and the upper triangle as float16, each times 2^its exponent. Encoding 3 (quantized): the matrix's block exponent int8, the state entries as int32 in mm (mm/s) from the home point, then the upper triangle as int16, each times 2^exponent. The rest is zero (MAVLink 2 drops trailing zeros on the wire).</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the filter step.</field>
      <field type="uint8_t" name="uav_id">Follower that computed the estimate (its MAVLink system id).</field>
      <field type="uint8_t" name="stage">As FLEET_ESTIMATE.stage: 0..254 a consensus round, 255 the step's published final estimate.</field>
      <field type="uint8_t" name="dim">State dimension: 2 or 4, as FLEET_ESTIMATE.dim.</field>
      <field type="uint8_t" name="flags" enum="FLEETTRACK_ESTIMATE_FLAGS" display="bitmask">State of the follower's filter.</field>
      <field type="uint8_t" name="encoding">Number encoding of data: 1 float32, 2 float16, 3 quantized.</field>
      <field type="uint8_t[56]" name="data">The packed state and matrix (layout above).</field>
    </message>
    <message id="42118" name="FLEET_SCAN_RELAY">
      <description>One part of a follower's round message of a multi-target scenario flown by relaying scans (fusion rule "relay"): the scans the sender learned in the round before, each named by the follower whose sensor took it (origin) and its instant (scan_usec), cut into parts of 26 detections and sent back to back. A receiver (and the simulator's link hub) uses a message once all its parts of (uav_id, time_usec, stage) are in; a scan is the run of consecutive parts of one (origin, scan_usec). A message of no scan is one part with origin 0 and count 0.</description>
      <field type="uint64_t" name="time_usec" units="us">Simulation time of the sender's step.</field>
      <field type="uint64_t" name="scan_usec" units="us">Simulation time of this part's scan.</field>
      <field type="uint64_t" name="isolated" display="bitmask">Followers the sender holds faulty (bit i-1: follower i), left out of every tracker.</field>
      <field type="uint16_t" name="part">0-based index of this part in the message.</field>
      <field type="uint16_t" name="parts">Number of parts of the message (1..65535).</field>
      <field type="uint8_t" name="uav_id">Follower that sent the message (its MAVLink system id).</field>
      <field type="uint8_t" name="stage">Round of this step (0..254).</field>
      <field type="uint8_t" name="origin">Follower whose sensor took this part's scan; 0: the message holds no scan.</field>
      <field type="uint8_t" name="count">Detections in this part (0..26): the first count entries of the arrays are used, the rest are 0.</field>
      <field type="float" name="variance" units="m^2">Position noise variance of every detection of the scan, per axis.</field>
      <field type="float[26]" name="east" units="m">East of each detection in the local ENU frame.</field>
      <field type="float[26]" name="north" units="m">North of each detection in the local ENU frame.</field>
    </message>
  </messages>
</mavlink>

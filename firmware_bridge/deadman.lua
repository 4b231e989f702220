-- unilcd-rc deadman for ArduPilot Rover: stops the car when the companion computer goes silent.
--
-- The firmware's own timers are slow (GCS failsafe >= 2 s + 1 s, GUIDED target timeout a fixed
-- 3 s), and nothing in the companion's process can act once that process is dead. This script
-- runs on the autopilot. When the companion's heartbeat (gcs:last_seen(): HEARTBEAT, RC override
-- or MANUAL_CONTROL from MAV_GCS_SYSID) has been silent for SILENCE_MS while armed, it brakes
-- (GUIDED with a zero speed target: the firmware's speed loop brakes actively; HOLD only coasts),
-- then, once the car is below STOP_MPS or after BRAKE_MAX_MS, selects HOLD and disarms. It latches
-- until the vehicle is disarmed; the bridge must arm again to move.
-- Installed by `python -m firmware_bridge install-deadman`, which writes the constants below.
-- It reports its state at 1 Hz as NAMED_VALUE_FLOAT "DEADMAN" (0 disarmed, 1 watching,
-- 2 tripped), which `python -m firmware_bridge probe` shows.

local SILENCE_MS = 500
local STOP_MPS = 0.2
local BRAKE_MAX_MS = 3000
local PERIOD_MS = 20
local MODE_HOLD = 4
local MODE_GUIDED = 15

local DISARMED, WATCHING, TRIPPED = 0, 1, 2
local state = DISARMED
local trip_ms = 0
local last_report_ms = 0

local function ground_speed()
  local v = ahrs:groundspeed_vector()
  if v then
    return v:length()
  end
  return nil
end

local function brake(now)
  local speed = ground_speed()
  local elapsed = now - trip_ms
  if (speed ~= nil and speed < STOP_MPS) or elapsed > BRAKE_MAX_MS then
    vehicle:set_mode(MODE_HOLD)
    arming:disarm()
    gcs:send_text(4, string.format("deadman: stopped after %d ms (%.2f m/s): HOLD, disarmed",
                                   elapsed, speed or -1))
    return
  end
  if vehicle:get_mode() ~= MODE_GUIDED and not vehicle:set_mode(MODE_GUIDED) then
    vehicle:set_mode(MODE_HOLD)  -- no position estimate: coasting is all that is left
    arming:disarm()
    gcs:send_text(4, "deadman: GUIDED refused: HOLD, disarmed")
    return
  end
  vehicle:set_desired_turn_rate_and_speed(0, 0)
end

function update()
  local now = millis():toint()
  if not arming:is_armed() then
    state = DISARMED
  elseif state ~= TRIPPED then
    local seen = gcs:last_seen():toint()
    local silent = now - seen
    if seen ~= 0 and silent >= SILENCE_MS then
      state = TRIPPED
      trip_ms = now
      gcs:send_text(2, string.format("deadman: companion silent %d ms, braking", silent))
    else
      state = WATCHING
    end
  end
  if state == TRIPPED and arming:is_armed() then
    brake(now)
  end
  if now - last_report_ms >= 1000 then
    last_report_ms = now
    gcs:send_named_float("DEADMAN", state)
  end
  return update, PERIOD_MS
end

gcs:send_text(6, string.format("deadman: watching the companion (silence %d ms)", SILENCE_MS))
return update, PERIOD_MS

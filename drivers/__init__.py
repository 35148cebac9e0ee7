"""Device drivers: sans-I/O codecs and thin pyserial/OpenCV transports. Imports nothing from `backend`.

One robot's devices, the protocol each speaks, and where it lives:

=========  ==========================================  =====================  ===========================
device     protocol                                    driver                 emulator (drivers/sim/emulators)
=========  ==========================================  =====================  ===========================
3 x RFID   NXP PN532 HSU frames, 115200 8N1; NTAG21x    `pn532.PN532Reader`    `pn532.PN532Emulator`
           READ/WRITE; the tag record of `tag_format`
wheels     Basicmicro RoboClaw packet serial, CRC-16    `roboclaw.RoboClawWheels`  `roboclaw.RoboClawEmulator`
gyro       Bosch BNO055 UART (AA/BB/EE), EUL_Heading    `bno055.BNO055Gyro`    `bno055.BNO055Emulator`
head       ROBOTIS Dynamixel Protocol 2.0 (IDs 1, 2)    `dynamixel.DynamixelHead`  `head.HeadEmulator`
camera     OpenCV VideoCapture (UVC side-by-side or     `camera.*Camera`       the simulator's renderer
           two devices), image directories, logs
=========  ==========================================  =====================  ===========================

Every serial driver is a `transport.PolledSerialDevice`: it opens a URL with
`serial.serial_for_url` (a device path, a pty, `socket://host:port` through a serial bridge),
initializes the device, polls it, emits typed `events` and recovers by itself — protocol
errors are counted and re-initialize the device, a vanished port is reopened with back-off.
Each request goes through one `request.Exchange` (write, read until the codec yields the
reply, reject a valid frame answering another command or address, retry where the device
asks); the codecs themselves stay pure bytes-in/events-out, so each driver only states
which parsed frame answers its request. Ports are opened exclusively: a second program on
the same adapter gets "in use by another program", not half of the replies.
`devices.DeviceSet.from_config` builds a robot's set from a dict of URLs and merges all
events into one queue; `devices.LogDeviceSet` replays a sensor log (`log`) through the same
interface. On hardware, give each adapter a stable name with a udev rule, e.g.

    SUBSYSTEM=="tty", ATTRS{serial}=="A10K1234", SYMLINK+="tableside/rfid-left"

and use `/dev/tableside/rfid-left` as its URL; the emulators imitate exactly that (a symlink
to the current pty), so unplug/replug behaves the same in tests as on the robot.
"""

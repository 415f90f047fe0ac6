//! A protocol-v1 device and INS client for the aligner, written from `PROTOCOL.md` alone.
//!
//! It is the kind of client the protocol is for and that no one on the aligner's side wrote: a
//! Rust program with its own zenoh binding (zenoh's Rust crate, not zenoh-python) and its own
//! MessagePack encoder (rmp-serde), whose messages are typed structs. A field the protocol
//! names but the aligner sends with another type, or leaves out, fails to decode here, as it
//! would in any typed client. Unknown keys are ignored, as the protocol asks of clients.
//!
//! One run, against an aligner at `--connect ENDPOINT` (zenoh client mode, scouting off):
//! 1. a state query for the device, which the aligner does not know yet (`unknown_device`);
//! 2. its calibration (`none`), then a `set` command with the hard-iron offset the simulated
//!    magnetometer carries, and the state of the device so provisioned (no rows yet);
//! 3. a DeviceInfo, then RawBatches of a static phone (RFU axes) at `--roll/--pitch/--yaw`
//!    degrees, 100 Hz, 10 samples a batch, the magnetometer at 50 Hz (nil rows between). Each
//!    batch waits for its AttitudeBatch (`seq` echoed, one row per sample) before the next;
//! 4. once the attitude is `aligned`, one more second, then a malformed batch (accelerometer
//!    rows of 2), whose Diagnostic must come, and a good batch with the same `seq` after it;
//! 5. the device's state and the aligner's status;
//! 6. a `fit` command with samples of a turned phone for a second name (`DEVICE.fit`), a
//!    `finish` without `start` (an error reply), the wildcard calibration and state queries,
//!    and the aligner's liveliness token.
//!
//! It prints one JSON line (stdout) of what it saw, for the test that runs it
//! (`tests/test_rust_client.py`). Units: SI on the wire, as the protocol says; the summary's
//! `*_deg` fields are degrees. Exit 0 when every step got a decodable reply, else 1 with the
//! reason on stderr.

#![allow(non_snake_case)] // the wire's field names carry their units: hard_iron_uT, field_uT

use std::collections::HashMap;
use std::process::ExitCode;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use zenoh::bytes::Encoding;
use zenoh::Wait;

/// The protocol's encoding. zenoh has no predefined id for MessagePack, so this is a custom
/// encoding (id 0xFFFF, the string as its schema), the one zenoh-python's
/// `Encoding("application/msgpack")` makes: the two compare equal.
fn msgpack_encoding() -> Encoding {
    Encoding::from("application/msgpack")
}

const G: f64 = 9.80665; // m/s²
const FIELD_NORTH_UT: f64 = 20.0; // µT, horizontal component of the simulated Earth field
const FIELD_DOWN_UT: f64 = 45.0; // µT, vertical component (dip 66°)
const HARD_IRON_UT: [f64; 3] = [12.0, -7.5, 30.0]; // µT, in the device's RFU axes
const GYRO_BIAS_RAD_S: [f64; 3] = [0.010, -0.020, 0.015]; // rad/s, RFU
const RATE_HZ: f64 = 100.0;
const BATCH: usize = 10;
const REPLY_TIMEOUT: Duration = Duration::from_secs(10);

// ---- messages the client sends (PROTOCOL.md: RawBatch, DeviceInfo, CalibrationCommand) ----

#[derive(Serialize)]
struct RawBatch {
    v: u32,
    seq: u64,
    t: Vec<f64>,
    acc: Vec<Vec<f64>>,
    gyr: Vec<[f64; 3]>,
    mag: Vec<Option<[f64; 3]>>,
    frame: &'static str,
}

#[derive(Serialize)]
struct DeviceInfo {
    v: u32,
    model: &'static str,
    frame: &'static str,
    rate_hz: f64,
    acc_noise_m_s2: f64,
    gyr_noise_rad_s: f64,
    mag_noise_uT: f64,
    #[serde(skip_serializing_if = "Option::is_none")]
    filter: Option<String>,
}

#[derive(Serialize)]
struct Command {
    v: u32,
    action: &'static str,
}

#[derive(Serialize)]
struct FitCalibration {
    v: u32,
    action: &'static str,
    mag: Vec<[f64; 3]>,
}

#[derive(Serialize)]
struct SetCalibration {
    v: u32,
    action: &'static str,
    model: &'static str,
    hard_iron_uT: [f64; 3],
    soft_iron: [[f64; 3]; 3],
    field_uT: f64,
}

// ---- messages the client reads: every field the protocol names, with its type ----

#[derive(Deserialize, Debug)]
struct AttitudeBatch {
    v: u32,
    device: String,
    seq: u64,
    t: Vec<f64>,
    q: Vec<[f64; 4]>,
    rpy: Vec<[f64; 3]>,
    cov: Vec<[f64; 9]>,
    gyro_bias: [f64; 3],
    gyro_bias_sigma: [f64; 3],
    status: Status,
    flags: HashMap<String, bool>,
    filter: String,
}

#[derive(Deserialize, Debug, Clone, Copy, PartialEq, Serialize)]
#[serde(rename_all = "lowercase")]
enum Status {
    Initializing,
    Aligning,
    Aligned,
    Degraded,
}

/// The latest row and the bias are nil in the state of a device that has not streamed yet (one
/// provisioned with a calibration: PROTOCOL.md's "holds a calibration for").
#[derive(Deserialize, Debug)]
struct DeviceState {
    v: u32,
    device: String,
    t: Option<f64>,
    q: Option<[f64; 4]>,
    rpy: Option<[f64; 3]>,
    cov: Option<[f64; 9]>,
    gyro_bias: Option<[f64; 3]>,
    gyro_bias_sigma: Option<[f64; 3]>,
    status: Status,
    flags: HashMap<String, bool>,
    filter: String,
    aligned_at: Option<f64>,
    time_to_align_s: Option<f64>,
    samples: u64,
    batches: u64,
    rejected: u64,
    gaps: u64,
}

/// Any CalibrationRecord: the fields every status has.
#[derive(Deserialize, Debug)]
struct CalibrationHead {
    v: u32,
    device: String,
    status: String,
    revision: u64,
}

/// A record of status `calibrated`: every field of the protocol's table has a value.
#[derive(Deserialize, Debug)]
struct CalibratedRecord {
    device: String,
    status: String,
    model: String,
    hard_iron_uT: [f64; 3],
    soft_iron: [[f64; 3]; 3],
    field_uT: f64,
    residual_uT: f64,
    coverage: f64,
    samples: u64,
    revision: u64,
    updated_unix_s: f64,
}

/// An error reply or a Diagnostic: `{"v": 1, "error": CODE, "message": str}` plus context.
#[derive(Deserialize, Debug)]
struct ErrorMessage {
    v: u32,
    error: String,
    message: String,
    seq: Option<u64>,
    device: Option<String>,
}

#[derive(Deserialize, Debug)]
struct ServiceStatus {
    v: u32,
    instance: String,
    version: String,
    uptime_s: f64,
    devices: u64,
    samples_in: u64,
    batches_in: u64,
    batches_rejected: u64,
    batches_dropped: u64,
    samples_per_s: f64,
}

// ---- a static phone ----

/// xorshift64* and Box-Muller: reproducible sensor noise without a dependency.
struct Noise(u64);

impl Noise {
    fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        ((self.0.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 11) as f64 + 0.5) / (1u64 << 53) as f64
    }
    fn gauss(&mut self, sigma: f64) -> f64 {
        let (u1, u2) = (self.uniform(), self.uniform());
        sigma * (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Body FRD → NED rotation of roll, pitch, yaw (rad), ZYX order, as the protocol's `rpy`.
fn ned_from_frd(roll: f64, pitch: f64, yaw: f64) -> [[f64; 3]; 3] {
    let (sr, cr, sp, cp, sy, cy) = (roll.sin(), roll.cos(), pitch.sin(), pitch.cos(), yaw.sin(), yaw.cos());
    [
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ]
}

/// A NED vector in the device's RFU axes (FRD x = RFU y, FRD y = RFU x, FRD z = −RFU z).
fn rfu_of_ned(r: &[[f64; 3]; 3], ned: [f64; 3]) -> [f64; 3] {
    let frd: Vec<f64> = (0..3).map(|j| (0..3).map(|i| r[i][j] * ned[i]).sum()).collect();
    [frd[1], frd[0], -frd[2]]
}

struct Phone {
    acc: [f64; 3],
    mag: [f64; 3],
    noise: Noise,
}

impl Phone {
    fn new(roll: f64, pitch: f64, yaw: f64) -> Phone {
        let r = ned_from_frd(roll, pitch, yaw);
        let acc = rfu_of_ned(&r, [0.0, 0.0, -G]); // specific force at rest: −g in NED
        let field = rfu_of_ned(&r, [FIELD_NORTH_UT, 0.0, FIELD_DOWN_UT]);
        let mag = [field[0] + HARD_IRON_UT[0], field[1] + HARD_IRON_UT[1], field[2] + HARD_IRON_UT[2]];
        Phone {
            acc,
            mag,
            noise: Noise(0x9E37_79B9_7F4A_7C15),
        }
    }

    fn batch(&mut self, seq: u64, first: usize) -> RawBatch {
        let mut b = RawBatch {
            v: 1,
            seq,
            t: vec![],
            acc: vec![],
            gyr: vec![],
            mag: vec![],
            frame: "RFU",
        };
        for k in first..first + BATCH {
            let n = &mut self.noise;
            b.t.push(k as f64 / RATE_HZ);
            b.acc.push(self.acc.iter().map(|a| a + n.gauss(0.02)).collect());
            b.gyr.push([0, 1, 2].map(|i| GYRO_BIAS_RAD_S[i] + n.gauss(0.003)));
            b.mag.push(if k % 2 == 0 { Some([0, 1, 2].map(|i| self.mag[i] + n.gauss(0.4))) } else { None });
        }
        b
    }
}

// ---- the bus ----

struct Client {
    session: zenoh::Session,
    device: String,
}

/// A query's answer: Ok(payload) for a reply, Err(payload) for an error reply.
type Reply = Result<Vec<u8>, Vec<u8>>;

fn msgpack<T: Serialize>(value: &T) -> Vec<u8> {
    rmp_serde::to_vec_named(value).expect("every message here serializes")
}

fn decode<T: for<'de> Deserialize<'de>>(what: &str, payload: &[u8]) -> Result<T, String> {
    rmp_serde::from_slice(payload).map_err(|e| format!("{what}: does not decode as the protocol's type: {e}"))
}

fn check_encoding(what: &str, encoding: &Encoding) -> Result<(), String> {
    if *encoding == msgpack_encoding() {
        Ok(())
    } else {
        Err(format!("{what}: encoding {encoding}, the protocol says application/msgpack"))
    }
}

impl Client {
    fn put(&self, suffix: &str, payload: Vec<u8>) -> Result<(), String> {
        let key = format!("imu/{}/{suffix}", self.device);
        self.session.put(&key, payload).encoding(msgpack_encoding()).wait().map_err(|e| format!("put {key}: {e}"))
    }

    /// The first reply to a query (a payload makes it a command).
    fn query(&self, key: &str, payload: Option<Vec<u8>>) -> Result<Reply, String> {
        let first = self.query_all(key, payload)?.into_iter().next();
        first.map(|(_, reply)| reply).ok_or(format!("get {key}: no reply within {REPLY_TIMEOUT:?}"))
    }

    /// Every reply to a (wildcard) query, as (key, Ok(payload)) or ("", Err(payload)), each in
    /// the protocol's encoding.
    fn query_all(&self, key: &str, payload: Option<Vec<u8>>) -> Result<Vec<(String, Reply)>, String> {
        let mut get = self.session.get(key).timeout(REPLY_TIMEOUT);
        if let Some(p) = payload {
            get = get.payload(p).encoding(msgpack_encoding());
        }
        let replies = get.wait().map_err(|e| format!("get {key}: {e}"))?;
        let mut out = vec![];
        while let Ok(reply) = replies.recv() {
            out.push(match reply.result() {
                Ok(sample) => {
                    check_encoding(key, sample.encoding())?;
                    (sample.key_expr().to_string(), Ok(sample.payload().to_bytes().into_owned()))
                }
                Err(err) => {
                    check_encoding(key, err.encoding())?;
                    (String::new(), Err(err.payload().to_bytes().into_owned()))
                }
            });
        }
        Ok(out)
    }
}

/// `fit` samples: the field of a phone turned through every orientation (a Fibonacci sphere of
/// `n` directions, the field's strength in µT), plus a hard-iron offset and noise.
fn sphere_samples(n: usize, field_uT: f64, offset_uT: [f64; 3], noise: &mut Noise) -> Vec<[f64; 3]> {
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    (0..n)
        .map(|i| {
            let z = 1.0 - 2.0 * (i as f64 + 0.5) / n as f64;
            let (r, phi) = ((1.0 - z * z).sqrt(), golden * i as f64);
            let dir = [r * phi.cos(), r * phi.sin(), z];
            [0, 1, 2].map(|k| offset_uT[k] + field_uT * dir[k] + noise.gauss(0.3))
        })
        .collect()
}

struct Args {
    connect: String,
    device: String,
    rpy_deg: [f64; 3],
    filter: Option<String>,
    max_seconds: f64,
}

fn parse_args() -> Result<Args, String> {
    let mut a = Args {
        connect: "tcp/127.0.0.1:7447".into(),
        device: "rust-phone".into(),
        rpy_deg: [0.0; 3],
        filter: None,
        max_seconds: 30.0,
    };
    let mut it = std::env::args().skip(1);
    while let Some(flag) = it.next() {
        let mut value = || it.next().ok_or(format!("{flag} needs a value"));
        let number = |s: String| s.parse::<f64>().map_err(|_| format!("{flag}: not a number: {s}"));
        match flag.as_str() {
            "--connect" => a.connect = value()?,
            "--device" => a.device = value()?,
            "--roll" => a.rpy_deg[0] = number(value()?)?,
            "--pitch" => a.rpy_deg[1] = number(value()?)?,
            "--yaw" => a.rpy_deg[2] = number(value()?)?,
            "--filter" => a.filter = Some(value()?),
            "--max-seconds" => a.max_seconds = number(value()?)?,
            _ => {
                return Err(format!(
                    "unknown option {flag}; options: --connect ENDPOINT --device NAME --roll/--pitch/--yaw DEG --filter NAME --max-seconds S"
                ))
            }
        }
    }
    Ok(a)
}

fn run(args: Args) -> Result<serde_json::Value, String> {
    let mut config = zenoh::Config::default();
    for (key, value) in [
        ("mode", "\"client\"".to_string()),
        ("connect/endpoints", format!("[\"{}\"]", args.connect)),
        ("scouting/multicast/enabled", "false".to_string()),
    ] {
        config.insert_json5(key, &value).map_err(|e| format!("config {key}: {e}"))?;
    }
    let session = zenoh::open(config).wait().map_err(|e| format!("open a zenoh session to {}: {e}", args.connect))?;
    let client = Client { session, device: args.device.clone() };
    let dev = &args.device;
    let attitude = client.session.declare_subscriber(format!("imu/{dev}/attitude")).wait().map_err(|e| e.to_string())?;
    let diagnostics = client.session.declare_subscriber(format!("imu/{dev}/diagnostics")).wait().map_err(|e| e.to_string())?;

    // 1. a device the aligner has not seen
    let unknown: ErrorMessage = match client.query(&format!("imu/{dev}/state"), None)? {
        Err(p) => decode("state error reply", &p)?,
        Ok(_) => return Err("state of a device never streamed: a reply, the protocol says unknown_device".into()),
    };

    // 2. its calibration, then provisioning it before it streams
    let calibration_key = format!("imu/{dev}/calibration");
    let before: CalibrationHead = decode(
        "calibration record",
        &client
            .query(&calibration_key, None)?
            .map_err(|p| format!("calibration query: error reply {}", String::from_utf8_lossy(&p)))?,
    )?;
    let field = (FIELD_NORTH_UT.powi(2) + FIELD_DOWN_UT.powi(2)).sqrt();
    let set = SetCalibration {
        v: 1,
        action: "set",
        model: "hard_iron",
        hard_iron_uT: HARD_IRON_UT,
        soft_iron: [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        field_uT: field,
    };
    let set_reply = client
        .query(&calibration_key, Some(msgpack(&set)))?
        .map_err(|p| format!("set: error reply {}", String::from_utf8_lossy(&p)))?;
    let stored: CalibratedRecord = decode("calibration record after set", &set_reply)?;
    let provisioned: DeviceState = decode(
        "DeviceState",
        &client
            .query(&format!("imu/{dev}/state"), None)?
            .map_err(|p| format!("state after set: error reply {}", String::from_utf8_lossy(&p)))?,
    )?;

    // 3. stream until aligned, then one more second
    let info = DeviceInfo {
        v: 1,
        model: "imu-device-rs",
        frame: "RFU",
        rate_hz: RATE_HZ,
        acc_noise_m_s2: 0.02,
        gyr_noise_rad_s: 0.003,
        mag_noise_uT: 0.4,
        filter: args.filter.clone(),
    };
    client.put("info", msgpack(&info))?;
    let [roll, pitch, yaw] = args.rpy_deg.map(f64::to_radians);
    let mut phone = Phone::new(roll, pitch, yaw);
    let (mut seq, mut sample, mut rows, mut batches) = (0u64, 0usize, 0usize, 0u64);
    let mut aligned_at_sample: Option<usize> = None;
    let mut last: Option<AttitudeBatch> = None;
    let mut statuses: Vec<Status> = vec![];
    let mut flags_seen: Vec<String> = vec![];
    while (sample as f64) < args.max_seconds * RATE_HZ {
        client.put("raw", msgpack(&phone.batch(seq, sample)))?;
        let got = attitude
            .recv_timeout(REPLY_TIMEOUT)
            .map_err(|e| e.to_string())?
            .ok_or(format!("no AttitudeBatch for seq {seq} within {REPLY_TIMEOUT:?}"))?;
        check_encoding("attitude", got.encoding())?;
        let att: AttitudeBatch = decode("AttitudeBatch", &got.payload().to_bytes())?;
        if att.v != 1 || att.seq != seq || att.device != *dev {
            return Err(format!("AttitudeBatch v {} device {} seq {}, sent seq {seq} as {dev}", att.v, att.device, att.seq));
        }
        let n = att.t.len();
        if n != BATCH || att.q.len() != n || att.rpy.len() != n || att.cov.len() != n {
            return Err(format!(
                "AttitudeBatch seq {seq}: rows t/q/rpy/cov {} {} {} {}, sent {BATCH} samples",
                n,
                att.q.len(),
                att.rpy.len(),
                att.cov.len()
            ));
        }
        if statuses.last() != Some(&att.status) {
            statuses.push(att.status);
        }
        flags_seen = att.flags.keys().cloned().collect();
        rows += n;
        batches += 1;
        sample += BATCH;
        seq += 1;
        if att.status == Status::Aligned && aligned_at_sample.is_none() {
            aligned_at_sample = Some(sample);
        }
        last = Some(att);
        if aligned_at_sample.is_some_and(|s| sample >= s + RATE_HZ as usize) {
            break;
        }
    }
    let last = last.ok_or("no batch sent: --max-seconds too small")?;

    // 4. a malformed batch (acc rows of 2) is rejected whole and reported; the next batch, with
    //    the same seq, goes on
    let mut bad = phone.batch(seq, sample);
    for row in bad.acc.iter_mut() {
        row.truncate(2);
    }
    let mut earlier: Vec<serde_json::Value> = vec![]; // Diagnostics before it (a DeviceInfo refused, say)
    while let Ok(Some(d)) = diagnostics.try_recv() {
        let d: ErrorMessage = decode("Diagnostic", &d.payload().to_bytes())?;
        earlier.push(serde_json::json!({"error": d.error, "message": d.message, "seq": d.seq}));
    }
    client.put("raw", msgpack(&bad))?;
    let diag_sample = diagnostics.recv_timeout(REPLY_TIMEOUT).map_err(|e| e.to_string())?.ok_or("no Diagnostic for the malformed batch")?;
    check_encoding("diagnostics", diag_sample.encoding())?;
    let diag: ErrorMessage = decode("Diagnostic", &diag_sample.payload().to_bytes())?;
    if let Ok(Some(extra)) = attitude.try_recv() {
        return Err(format!(
            "an AttitudeBatch for the malformed batch: {:?}",
            decode::<AttitudeBatch>("AttitudeBatch", &extra.payload().to_bytes())?.seq
        ));
    }
    client.put("raw", msgpack(&phone.batch(seq, sample)))?;
    let after = attitude.recv_timeout(REPLY_TIMEOUT).map_err(|e| e.to_string())?.ok_or("no AttitudeBatch after the malformed batch")?;
    let after: AttitudeBatch = decode("AttitudeBatch", &after.payload().to_bytes())?;
    rows += after.t.len();
    batches += 1;

    // 5. state and status
    let state: DeviceState = decode(
        "DeviceState",
        &client
            .query(&format!("imu/{dev}/state"), None)?
            .map_err(|p| format!("state: error reply {}", String::from_utf8_lossy(&p)))?,
    )?;
    let (Some(t), Some(q), Some(rpy), Some(cov), Some(bias), Some(bias_sigma)) = (state.t, state.q, state.rpy, state.cov, state.gyro_bias, state.gyro_bias_sigma) else {
        return Err(format!("state of a streaming device without its latest row: {state:?}"));
    };
    let status: ServiceStatus = decode(
        "ServiceStatus",
        &client.query("aligner/*/status", None)?.map_err(|p| format!("status: error reply {}", String::from_utf8_lossy(&p)))?,
    )?;

    // 6. a calibration fitted from samples sent in the command, for a second device name, then
    //    the wildcard queries (one reply per device the aligner knows) and a command refused
    let fit_device = format!("{dev}.fit");
    let fit_offset = [-20.0, 15.0, 5.0];
    let fit = FitCalibration {
        v: 1,
        action: "fit",
        mag: sphere_samples(800, field, fit_offset, &mut Noise(7)),
    };
    let fitted: CalibratedRecord = decode(
        "calibration record after fit",
        &client
            .query(&format!("imu/{fit_device}/calibration"), Some(msgpack(&fit)))?
            .map_err(|p| format!("fit: error reply {}", String::from_utf8_lossy(&p)))?,
    )?;
    let refused: ErrorMessage = match client.query(&calibration_key, Some(msgpack(&Command { v: 1, action: "finish" })))? {
        Err(p) => decode("finish without start: error reply", &p)?,
        Ok(_) => return Err("finish without start: a record, expected an error reply".into()),
    };
    let mut wildcard = serde_json::Map::new();
    for kind in ["calibration", "state"] {
        let mut keys = vec![];
        for (key, reply) in client.query_all(&format!("imu/*/{kind}"), None)? {
            let payload = reply.map_err(|p| format!("imu/*/{kind}: error reply {}", String::from_utf8_lossy(&p)))?;
            let name = if kind == "state" {
                decode::<DeviceState>(&key, &payload)?.device
            } else {
                decode::<CalibrationHead>(&key, &payload)?.device
            };
            if key != format!("imu/{name}/{kind}") {
                return Err(format!("reply on {key} is about {name}"));
            }
            keys.push(key);
        }
        keys.sort();
        wildcard.insert(kind.to_string(), keys.into());
    }
    let tokens = client.session.liveliness().get("aligner/*").timeout(REPLY_TIMEOUT).wait().map_err(|e| format!("liveliness get: {e}"))?;
    let mut liveliness: Vec<String> = vec![];
    while let Ok(token) = tokens.recv() {
        if let Ok(sample) = token.result() {
            liveliness.push(sample.key_expr().to_string());
        }
    }

    let deg = |r: f64| r.to_degrees();
    let sigma_deg = |cov: &[f64; 9]| [0, 4, 8].map(|i| deg(cov[i].sqrt()));
    Ok(serde_json::json!({
        "unknown_state": {"v": unknown.v, "error": unknown.error, "message": unknown.message},
        "calibration_before": {"v": before.v, "device": before.device, "status": before.status, "revision": before.revision},
        "calibration_set": {"device": stored.device, "status": stored.status, "model": stored.model, "hard_iron_uT": stored.hard_iron_uT,
                             "soft_iron": stored.soft_iron, "field_uT": stored.field_uT, "residual_uT": stored.residual_uT, "coverage": stored.coverage,
                             "samples": stored.samples, "revision": stored.revision, "updated_unix_s": stored.updated_unix_s},
        "sent": {"batches": batches, "samples": rows, "truth_rpy_deg": args.rpy_deg, "hard_iron_uT": HARD_IRON_UT, "gyro_bias_rad_s": GYRO_BIAS_RAD_S},
        "statuses": statuses,
        "aligned_after_s": aligned_at_sample.map(|s| s as f64 / RATE_HZ),
        "last_attitude": {"filter": last.filter, "status": last.status, "rpy_deg": last.rpy[BATCH - 1].map(deg), "sigma_deg": sigma_deg(&last.cov[BATCH - 1]),
                          "q": last.q[BATCH - 1], "gyro_bias_rad_s": last.gyro_bias, "gyro_bias_sigma_rad_s": last.gyro_bias_sigma, "flags": last.flags, "flag_names": flags_seen},
        "diagnostics_before": earlier,
        "diagnostic": {"v": diag.v, "error": diag.error, "message": diag.message, "seq": diag.seq, "device": diag.device},
        "after_malformed": {"seq": after.seq, "status": after.status, "rows": after.t.len()},
        "provisioned_state": {"v": provisioned.v, "device": provisioned.device, "t": provisioned.t, "q": provisioned.q, "rpy": provisioned.rpy, "cov": provisioned.cov,
                              "gyro_bias": provisioned.gyro_bias, "gyro_bias_sigma": provisioned.gyro_bias_sigma, "status": provisioned.status, "flags": provisioned.flags,
                              "filter": provisioned.filter, "aligned_at": provisioned.aligned_at, "time_to_align_s": provisioned.time_to_align_s,
                              "samples": provisioned.samples, "batches": provisioned.batches, "rejected": provisioned.rejected, "gaps": provisioned.gaps},
        "state": {"v": state.v, "device": state.device, "t": t, "q": q, "rpy_deg": rpy.map(deg), "sigma_deg": sigma_deg(&cov),
                  "gyro_bias_rad_s": bias, "gyro_bias_sigma_rad_s": bias_sigma, "status": state.status, "flags": state.flags, "filter": state.filter,
                  "aligned_at": state.aligned_at, "time_to_align_s": state.time_to_align_s,
                  "samples": state.samples, "batches": state.batches, "rejected": state.rejected, "gaps": state.gaps},
        "fitted": {"device": fit_device, "sent_offset_uT": fit_offset, "model": fitted.model, "hard_iron_uT": fitted.hard_iron_uT, "soft_iron": fitted.soft_iron,
                   "field_uT": fitted.field_uT, "residual_uT": fitted.residual_uT, "coverage": fitted.coverage, "samples": fitted.samples, "revision": fitted.revision},
        "finish_without_start": {"v": refused.v, "error": refused.error, "message": refused.message},
        "wildcard": wildcard,
        "liveliness": liveliness,
        "service": {"v": status.v, "instance": status.instance, "version": status.version, "uptime_s": status.uptime_s, "devices": status.devices,
                    "samples_in": status.samples_in, "batches_in": status.batches_in, "batches_rejected": status.batches_rejected,
                    "batches_dropped": status.batches_dropped, "samples_per_s": status.samples_per_s},
    }))
}

fn main() -> ExitCode {
    match parse_args().and_then(run) {
        Ok(summary) => {
            println!("{summary}");
            ExitCode::SUCCESS
        }
        Err(reason) => {
            eprintln!("imu-device-rs: {reason}");
            ExitCode::FAILURE
        }
    }
}

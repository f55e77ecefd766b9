//! The Control and ControlBatch streams' messages as the server reads and writes them: the same
//! bytes as prost's generated types, without an allocation per sample.
//!
//! prost gives every repeated field of every decoded message a `Vec` of its own and frees it with
//! the message: a state sample costs two allocations in, a torque reply five out, and a batch of
//! 50 samples ≈ 350 (a callgrind profile of the server put malloc and free at 17 % of its
//! instructions at 100 sessions; README, *Load and latency*). The server's side of ControlService
//! (`proto::server_v1`, generated a second time by `build.rs`) therefore uses these four types in
//! place of the generated `ControlRequest`, `ControlResponse`, `BatchRequest` and
//! `BatchResponse`:
//!
//! - [`ControlRequestIn`] and [`BatchRequestIn`] ([`Pooled`] around the generated message; the
//!   two differ only in their [`HotRequest`] impl) decode a state sample into a `StateSample`
//!   (and a batch into a `Vec<BatchSample>`) taken from a small per-thread pool, given back,
//!   cleared but with its capacity, when the message is dropped.
//!   prost's own merge functions do the parsing, so the result is the generated message, field
//!   for field, and the handlers read it as such.
//! - [`ControlResponseOut`] and [`BatchResponseOut`] carry a torque inline ([`TorqueOut`]: the
//!   core's fixed arrays, no `Vec`) and encode it straight from them; a batch's replies live in a
//!   pooled `Vec` ([`Replies`]) given back once the transport has encoded them.
//!
//! The pools are per thread because a connection, its streams and their codecs run on one thread
//! (`server::connection_threads`); a buffer dropped on another thread joins that thread's pool,
//! and each pool keeps a bounded number of buffers of bounded size, so memory stays bounded
//! whatever the traffic. Clients keep the generated types: tests decode these types' bytes with
//! prost and compare.

use std::cell::RefCell;
use std::thread::LocalKey;

use prost::bytes::{Buf, BufMut};
use prost::encoding::{
    check_wire_type, encode_key, encode_varint, encoded_len_varint, key_len, skip_field,
    DecodeContext, WireType,
};
use prost::{DecodeError, Message};

use crate::control::ControlOutput;
use crate::model::MAX_JOINTS;
use crate::session::Command;
use crate::wire::proto::v1 as pb;

/// Field numbers, from `proto/torqued/v1/control.proto`.
mod tag {
    pub const CONTROL_REQUEST_STATE: u32 = 3;
    pub const CONTROL_RESPONSE_TORQUE: u32 = 2;
    pub const BATCH_REQUEST_SAMPLES: u32 = 2;
    pub const BATCH_RESPONSE_REPLIES: u32 = 2;
    pub const SAMPLE_BATCH_SAMPLES: u32 = 1;
    pub const BATCH_SAMPLE_SESSION: u32 = 1;
    pub const BATCH_SAMPLE_STATE: u32 = 2;
    pub const REPLY_BATCH_REPLIES: u32 = 1;
    pub const BATCH_REPLY_SESSION: u32 = 1;
    pub const BATCH_REPLY_TORQUE: u32 = 2;
    pub const BATCH_REPLY_EVENT: u32 = 3;
    pub const TORQUE_SEQ: u32 = 1;
    pub const TORQUE_T_S: u32 = 2;
    pub const TORQUE_TAU_NM: u32 = 3;
    pub const TORQUE_DEADLINE_S: u32 = 4;
    pub const TORQUE_DIAGNOSTICS: u32 = 5;
    pub const TORQUE_MISSED_PERIODS: u32 = 6;
    pub const DIAGNOSTICS_E_RAD: u32 = 1;
    pub const DIAGNOSTICS_S: u32 = 2;
    pub const DIAGNOSTICS_K_STAR: u32 = 3;
    pub const DIAGNOSTICS_CLIPPED: u32 = 4;
}

// ---------------------------------------------------------------------------------------------
// The per-thread pools.

/// State samples kept per thread: two batches of the most sessions one carries (64,
/// `server::batch_stream::MAX_BATCH_SESSIONS`). A batch is dropped before the next is read, so a
/// thread serving one stream has one in use and one in the pool.
const KEEP_STATES: usize = 128;
/// Batch sample lists and reply lists kept per thread.
const KEEP_LISTS: usize = 4;
/// The most joints' worth of capacity a pooled state keeps, and the most entries a pooled list
/// keeps: a buffer grown past them by an outsized message (a refused 10⁵-joint sample, a 1 MiB
/// batch) is freed, not kept, so what the pools hold stays under 0.5 MB per thread.
const KEEP_JOINTS: usize = 4 * MAX_JOINTS;
const KEEP_ENTRIES: usize = 2 * KEEP_STATES;

thread_local! {
    static STATES: RefCell<Vec<pb::StateSample>> = const { RefCell::new(Vec::new()) };
    static SAMPLE_LISTS: RefCell<Vec<Vec<pb::BatchSample>>> = const { RefCell::new(Vec::new()) };
    static REPLY_LISTS: RefCell<Vec<Vec<BatchReplyOut>>> = const { RefCell::new(Vec::new()) };
}

/// One buffer from `pool`, or a new one when it is empty. Every buffer in a pool is cleared.
fn take<T: Default>(pool: &'static LocalKey<RefCell<Vec<T>>>) -> T {
    pool.try_with(|p| p.try_borrow_mut().ok().and_then(|mut p| p.pop()))
        .ok()
        .flatten()
        .unwrap_or_default()
}

/// Keeps a cleared buffer in `pool` unless it holds `keep` already (then it is freed).
fn give<T>(pool: &'static LocalKey<RefCell<Vec<T>>>, keep: usize, cleared: T) {
    // During thread exit the pool may be gone: the buffer is simply freed.
    let _ = pool.try_with(|p| {
        if let Ok(mut p) = p.try_borrow_mut() {
            if p.len() < keep {
                p.push(cleared);
            }
        }
    });
}

fn give_state(mut s: pb::StateSample) {
    if s.q_rad.capacity() > KEEP_JOINTS || s.qd_rad_s.capacity() > KEEP_JOINTS {
        return;
    }
    s.clear();
    give(&STATES, KEEP_STATES, s);
}

fn give_samples(mut samples: Vec<pb::BatchSample>) {
    for mut b in samples.drain(..) {
        if let Some(s) = b.state.take() {
            give_state(s);
        }
    }
    if samples.capacity() <= KEEP_ENTRIES {
        give(&SAMPLE_LISTS, KEEP_LISTS, samples);
    }
}

// ---------------------------------------------------------------------------------------------
// Inbound.

/// A request whose hot member reads into pooled buffers: `ControlRequest`'s state sample,
/// `BatchRequest`'s samples. Everything else is prost's generated code for the same message.
pub trait HotRequest: Message + Default {
    /// The name prost gives the message in a decode error.
    const NAME: &'static str;
    /// The oneof member's field number.
    const HOT_TAG: u32;
    /// Merges one occurrence of the hot member, as prost's oneof would: into the member already
    /// there, or into a pooled buffer that replaces any other member.
    fn merge_hot(
        &mut self,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError>;
    /// Takes the hot member's buffers back to the pool, leaving no member.
    fn release(&mut self);
}

/// A request read through the pool ([`HotRequest`]); the message is `.0`, read in place, and gives
/// its buffers back when dropped.
#[derive(Debug, Default)]
pub struct Pooled<M: HotRequest>(pub M);

/// `ControlRequest`, its state sample in a pooled `StateSample`.
pub type ControlRequestIn = Pooled<pb::ControlRequest>;
/// `BatchRequest`, its samples in a pooled list of pooled `StateSample`s.
pub type BatchRequestIn = Pooled<pb::BatchRequest>;

impl<M: HotRequest> Drop for Pooled<M> {
    fn drop(&mut self) {
        self.0.release();
    }
}

impl<M: HotRequest> Message for Pooled<M> {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        self.0.encode_raw(buf);
    }

    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        if tag != M::HOT_TAG {
            return self.0.merge_field(tag, wire_type, buf, ctx);
        }
        let merged = match contiguous(buf) {
            Some(mut bytes) => {
                let whole = bytes.len();
                let merged = self.0.merge_hot(wire_type, &mut bytes, ctx);
                let read = whole - bytes.len();
                buf.advance(read);
                merged
            }
            None => self.0.merge_hot(wire_type, buf, ctx),
        };
        merged.map_err(|mut e| {
            e.push(M::NAME, "msg");
            e
        })
    }

    fn encoded_len(&self) -> usize {
        self.0.encoded_len()
    }

    fn clear(&mut self) {
        self.0.release();
        self.0.clear();
    }
}

/// All of `buf`'s remaining bytes as one slice, when they are one (tonic's decode buffer is one
/// `BytesMut`, so always in the server). Decoding from the slice runs the same prost code on the
/// same bytes, so it reads the same message or fails alike; but prost reads a `Buf` a field, a
/// varint byte, a packed double at a time, each a bounds-checked call on tonic's buffer and a
/// pointer bump on a slice (a batch sample's decode, under callgrind: ≈ 2,200 instructions from
/// tonic's buffer, ≈ 1,000 from the slice; README, *Load and latency*).
fn contiguous(buf: &impl Buf) -> Option<&[u8]> {
    let bytes = buf.chunk();
    (bytes.len() == buf.remaining()).then_some(bytes)
}

impl HotRequest for pb::ControlRequest {
    const NAME: &'static str = "ControlRequest";
    const HOT_TAG: u32 = tag::CONTROL_REQUEST_STATE;

    fn merge_hot(
        &mut self,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        use pb::control_request::Msg;
        if let Some(Msg::State(s)) = &mut self.msg {
            return prost::encoding::message::merge(wire_type, s, buf, ctx);
        }
        let mut s = take(&STATES);
        let result = prost::encoding::message::merge(wire_type, &mut s, buf, ctx);
        self.msg = Some(Msg::State(s));
        result
    }

    fn release(&mut self) {
        if let Some(pb::control_request::Msg::State(s)) = self.msg.take() {
            give_state(s);
        }
    }
}

impl HotRequest for pb::BatchRequest {
    const NAME: &'static str = "BatchRequest";
    const HOT_TAG: u32 = tag::BATCH_REQUEST_SAMPLES;

    fn merge_hot(
        &mut self,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        use pb::batch_request::Msg;
        if let Some(Msg::Samples(batch)) = &mut self.msg {
            return prost::encoding::message::merge(wire_type, &mut PooledBatch(batch), buf, ctx);
        }
        let mut batch = pb::SampleBatch {
            samples: take(&SAMPLE_LISTS),
        };
        let result =
            prost::encoding::message::merge(wire_type, &mut PooledBatch(&mut batch), buf, ctx);
        self.msg = Some(Msg::Samples(batch));
        result
    }

    fn release(&mut self) {
        if let Some(pb::batch_request::Msg::Samples(batch)) = self.msg.take() {
            give_samples(batch.samples);
        }
    }
}

/// Decodes a `SampleBatch`'s samples with pooled states (prost's own would start each afresh).
struct PooledBatch<'a>(&'a mut pb::SampleBatch);

impl Message for PooledBatch<'_> {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        self.0.encode_raw(buf);
    }

    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        if tag != tag::SAMPLE_BATCH_SAMPLES {
            return skip_field(wire_type, tag, buf, ctx);
        }
        check_wire_type(WireType::LengthDelimited, wire_type)?;
        let mut sample = pb::BatchSample::default();
        let merged =
            prost::encoding::message::merge(wire_type, &mut PooledSample(&mut sample), buf, ctx);
        match merged {
            Ok(()) => {
                self.0.samples.push(sample);
                Ok(())
            }
            Err(mut e) => {
                if let Some(s) = sample.state.take() {
                    give_state(s);
                }
                e.push("SampleBatch", "samples");
                Err(e)
            }
        }
    }

    fn encoded_len(&self) -> usize {
        self.0.encoded_len()
    }

    fn clear(&mut self) {
        let samples = std::mem::take(&mut self.0.samples);
        give_samples(samples);
    }
}

/// Decodes a `BatchSample` into a pooled state.
struct PooledSample<'a>(&'a mut pb::BatchSample);

impl Message for PooledSample<'_> {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        self.0.encode_raw(buf);
    }

    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        match tag {
            tag::BATCH_SAMPLE_SESSION => {
                prost::encoding::uint32::merge(wire_type, &mut self.0.session, buf, ctx).map_err(
                    |mut e| {
                        e.push("BatchSample", "session");
                        e
                    },
                )
            }
            tag::BATCH_SAMPLE_STATE => {
                let state = self.0.state.get_or_insert_with(|| take(&STATES));
                prost::encoding::message::merge(wire_type, state, buf, ctx).map_err(|mut e| {
                    e.push("BatchSample", "state");
                    e
                })
            }
            _ => skip_field(wire_type, tag, buf, ctx),
        }
    }

    fn encoded_len(&self) -> usize {
        self.0.encoded_len()
    }

    fn clear(&mut self) {
        self.0.session = 0;
        if let Some(s) = self.0.state.take() {
            give_state(s);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Outbound.

/// A `TorqueCommand` held inline: the step's output as the core left it, encoded for the first
/// `dof` joints (what `convert::torque` would copy into five `Vec`s).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TorqueOut {
    pub seq: u64,
    pub t_s: f64,
    pub deadline_s: f64,
    pub missed_periods: u32,
    dof: usize,
    control: ControlOutput,
}

impl TorqueOut {
    /// The reply to the sample that gave `cmd`, for an arm of `dof` joints.
    pub fn new(cmd: &Command, dof: usize) -> Self {
        Self {
            seq: cmd.seq,
            t_s: cmd.t_s,
            deadline_s: cmd.deadline_s,
            missed_periods: cmd.missed_periods,
            dof: dof.min(MAX_JOINTS),
            control: cmd.control,
        }
    }

    /// The generated message with the same content (`convert::torque`'s).
    pub fn to_message(&self) -> pb::TorqueCommand {
        let cmd = Command {
            seq: self.seq,
            t_s: self.t_s,
            deadline_s: self.deadline_s,
            missed_periods: self.missed_periods,
            control: self.control,
            ..Command::default()
        };
        crate::wire::convert::torque(&cmd, self.dof)
    }

    fn diagnostics_len(&self) -> usize {
        use prost::encoding::{bool as pbool, double};
        let n = self.dof;
        let c = &self.control;
        double::encoded_len_packed(tag::DIAGNOSTICS_E_RAD, &c.e_rad[..n])
            + double::encoded_len_packed(tag::DIAGNOSTICS_S, &c.s[..n])
            + double::encoded_len_packed(tag::DIAGNOSTICS_K_STAR, &c.k_star[..n])
            + pbool::encoded_len_packed(tag::DIAGNOSTICS_CLIPPED, &c.clipped[..n])
    }

    /// The encoded length of the `TorqueCommand`, without its own key and length.
    fn len(&self) -> usize {
        use prost::encoding::{double, uint32, uint64};
        let mut len = 0;
        // As prost's generated code: proto3 scalars equal to their default are not written.
        if self.seq != 0 {
            len += uint64::encoded_len(tag::TORQUE_SEQ, &self.seq);
        }
        if self.t_s != 0.0 {
            len += double::encoded_len(tag::TORQUE_T_S, &self.t_s);
        }
        len += double::encoded_len_packed(tag::TORQUE_TAU_NM, &self.control.tau_nm[..self.dof]);
        if self.deadline_s != 0.0 {
            len += double::encoded_len(tag::TORQUE_DEADLINE_S, &self.deadline_s);
        }
        len += message_len(tag::TORQUE_DIAGNOSTICS, self.diagnostics_len());
        if self.missed_periods != 0 {
            len += uint32::encoded_len(tag::TORQUE_MISSED_PERIODS, &self.missed_periods);
        }
        len
    }

    /// Writes the `TorqueCommand` as field `tag` of the enclosing message.
    ///
    /// The body is written into a stack buffer first, each field with one bounds check, and then
    /// copied with one call. Written straight into the transport's `BytesMut` with prost's
    /// encoders, each of its ≈ 40 keys, doubles and flags was a capacity-checked call (README,
    /// *Load and latency*, has the instruction counts).
    fn encode(&self, tag: u32, buf: &mut impl BufMut) {
        let mut body = BodyWriter::new();
        self.write_body(&mut body);
        encode_key(tag, WireType::LengthDelimited, buf);
        encode_varint(body.len as u64, buf);
        buf.put_slice(body.written());
    }

    /// The `TorqueCommand`'s fields, as prost's generated code writes them.
    fn write_body(&self, w: &mut BodyWriter) {
        let n = self.dof;
        let c = &self.control;
        if self.seq != 0 {
            w.key(tag::TORQUE_SEQ, WireType::Varint);
            w.varint(self.seq);
        }
        if self.t_s != 0.0 {
            w.double(tag::TORQUE_T_S, self.t_s);
        }
        w.packed_doubles(tag::TORQUE_TAU_NM, &c.tau_nm[..n]);
        if self.deadline_s != 0.0 {
            w.double(tag::TORQUE_DEADLINE_S, self.deadline_s);
        }
        w.key(tag::TORQUE_DIAGNOSTICS, WireType::LengthDelimited);
        w.varint(self.diagnostics_len() as u64);
        w.packed_doubles(tag::DIAGNOSTICS_E_RAD, &c.e_rad[..n]);
        w.packed_doubles(tag::DIAGNOSTICS_S, &c.s[..n]);
        w.packed_doubles(tag::DIAGNOSTICS_K_STAR, &c.k_star[..n]);
        w.packed_bools(tag::DIAGNOSTICS_CLIPPED, &c.clipped[..n]);
        if self.missed_periods != 0 {
            w.key(tag::TORQUE_MISSED_PERIODS, WireType::Varint);
            w.varint(u64::from(self.missed_periods));
        }
    }
}

/// A `TorqueCommand` body written front to back into a stack buffer, in protobuf's encoding
/// (the tests compare every byte with prost's). Overflow panics, and cannot happen: the body of a
/// torque of at most `MAX_JOINTS` joints is at most `MAX_TORQUE_BODY` bytes.
struct BodyWriter {
    bytes: [u8; MAX_TORQUE_BODY],
    len: usize,
}

impl BodyWriter {
    fn new() -> Self {
        Self {
            bytes: [0; MAX_TORQUE_BODY],
            len: 0,
        }
    }

    fn written(&self) -> &[u8] {
        &self.bytes[..self.len]
    }

    /// The next `n` bytes, counted as written.
    fn next(&mut self, n: usize) -> &mut [u8] {
        let start = self.len;
        self.len += n;
        &mut self.bytes[start..self.len]
    }

    fn varint(&mut self, mut v: u64) {
        while v >= 0x80 {
            self.next(1)[0] = (v as u8) | 0x80;
            v >>= 7;
        }
        self.next(1)[0] = v as u8;
    }

    fn key(&mut self, tag: u32, wire_type: WireType) {
        self.varint(u64::from(tag << 3 | wire_type as u32));
    }

    fn double(&mut self, tag: u32, v: f64) {
        self.key(tag, WireType::SixtyFourBit);
        self.next(8).copy_from_slice(&v.to_le_bytes());
    }

    /// A packed repeated double; nothing when empty (as prost).
    fn packed_doubles(&mut self, tag: u32, values: &[f64]) {
        if values.is_empty() {
            return;
        }
        self.key(tag, WireType::LengthDelimited);
        self.varint(8 * values.len() as u64);
        let out = self.next(8 * values.len());
        for (o, v) in out.chunks_exact_mut(8).zip(values) {
            o.copy_from_slice(&v.to_le_bytes());
        }
    }

    /// A packed repeated bool; nothing when empty (as prost).
    fn packed_bools(&mut self, tag: u32, values: &[bool]) {
        if values.is_empty() {
            return;
        }
        self.key(tag, WireType::LengthDelimited);
        self.varint(values.len() as u64);
        for (o, v) in self.next(values.len()).iter_mut().zip(values) {
            *o = u8::from(*v);
        }
    }
}

/// The longest `TorqueCommand` body: `MAX_JOINTS` joints and every field written with its longest
/// varint — seq 11, t_s 9, tau_nm 58, deadline_s 9, diagnostics 186 (its key, a 2-byte length,
/// three packed doubles of 58 and the flags' 9), missed_periods 6: 279 bytes.
const MAX_TORQUE_BODY: usize =
    11 + 9 + (2 + 8 * MAX_JOINTS) + 9 + (3 + 3 * (2 + 8 * MAX_JOINTS) + (2 + MAX_JOINTS)) + 6;

/// Key, length and body of a message field whose body is `len` bytes.
fn message_len(tag: u32, len: usize) -> usize {
    key_len(tag) + encoded_len_varint(len as u64) + len
}

/// A `ControlResponse`: a torque written from [`TorqueOut`], anything else as generated.
#[derive(Debug)]
pub enum ControlResponseOut {
    Torque(TorqueOut),
    Message(pb::ControlResponse),
}

impl Message for ControlResponseOut {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        match self {
            Self::Torque(t) => t.encode(tag::CONTROL_RESPONSE_TORQUE, buf),
            Self::Message(m) => m.encode_raw(buf),
        }
    }

    /// Only clients read replies (with the generated type); were one read here, it would be
    /// read as the generated message.
    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        if let Self::Torque(t) = self {
            *self = Self::Message(pb::ControlResponse {
                msg: Some(pb::control_response::Msg::Torque(t.to_message())),
            });
        }
        match self {
            Self::Message(m) => m.merge_field(tag, wire_type, buf, ctx),
            Self::Torque(_) => Ok(()),
        }
    }

    fn encoded_len(&self) -> usize {
        match self {
            Self::Torque(t) => message_len(tag::CONTROL_RESPONSE_TORQUE, t.len()),
            Self::Message(m) => m.encoded_len(),
        }
    }

    fn clear(&mut self) {
        *self = Self::Message(pb::ControlResponse::default());
    }
}

/// One entry of a `ReplyBatch`.
#[derive(Debug, Clone, PartialEq)]
pub struct BatchReplyOut {
    pub session: u32,
    pub reply: ReplyOut,
}

/// A `BatchReply`'s answer.
// The torque is held inline on purpose: boxing it would allocate once per sample.
#[allow(clippy::large_enum_variant)]
#[derive(Debug, Clone, PartialEq)]
pub enum ReplyOut {
    Torque(TorqueOut),
    Event(pb::Event),
}

impl BatchReplyOut {
    fn len(&self) -> usize {
        let session = if self.session != 0 {
            prost::encoding::uint32::encoded_len(tag::BATCH_REPLY_SESSION, &self.session)
        } else {
            0
        };
        session
            + match &self.reply {
                ReplyOut::Torque(t) => message_len(tag::BATCH_REPLY_TORQUE, t.len()),
                ReplyOut::Event(e) => {
                    prost::encoding::message::encoded_len(tag::BATCH_REPLY_EVENT, e)
                }
            }
    }

    fn encode(&self, buf: &mut impl BufMut) {
        encode_key(tag::REPLY_BATCH_REPLIES, WireType::LengthDelimited, buf);
        encode_varint(self.len() as u64, buf);
        if self.session != 0 {
            prost::encoding::uint32::encode(tag::BATCH_REPLY_SESSION, &self.session, buf);
        }
        match &self.reply {
            ReplyOut::Torque(t) => t.encode(tag::BATCH_REPLY_TORQUE, buf),
            ReplyOut::Event(e) => prost::encoding::message::encode(tag::BATCH_REPLY_EVENT, e, buf),
        }
    }
}

/// A `ReplyBatch`'s replies, in a list taken from the per-thread pool and given back when
/// dropped (after the transport has encoded it).
#[derive(Debug)]
pub struct Replies(Vec<BatchReplyOut>);

impl Replies {
    /// An empty list with the capacity of an earlier one.
    pub fn new() -> Self {
        Self(take(&REPLY_LISTS))
    }

    /// A list of one.
    pub fn one(reply: BatchReplyOut) -> Self {
        let mut r = Self::new();
        r.push(reply);
        r
    }

    pub fn push(&mut self, reply: BatchReplyOut) {
        self.0.push(reply);
    }

    pub fn as_slice(&self) -> &[BatchReplyOut] {
        &self.0
    }

    /// The generated message with the same content.
    pub fn to_message(&self) -> pb::BatchResponse {
        let replies = self
            .0
            .iter()
            .map(|r| pb::BatchReply {
                session: r.session,
                reply: Some(match &r.reply {
                    ReplyOut::Torque(t) => pb::batch_reply::Reply::Torque(t.to_message()),
                    ReplyOut::Event(e) => pb::batch_reply::Reply::Event(e.clone()),
                }),
            })
            .collect();
        pb::BatchResponse {
            msg: Some(pb::batch_response::Msg::Replies(pb::ReplyBatch { replies })),
        }
    }

    fn len(&self) -> usize {
        self.0
            .iter()
            .map(|r| message_len(tag::REPLY_BATCH_REPLIES, r.len()))
            .sum()
    }
}

impl Default for Replies {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for Replies {
    fn drop(&mut self) {
        let mut list = std::mem::take(&mut self.0);
        if list.capacity() <= KEEP_ENTRIES {
            list.clear();
            give(&REPLY_LISTS, KEEP_LISTS, list);
        }
    }
}

/// A `BatchResponse`: replies written from [`Replies`], anything else as generated.
#[derive(Debug)]
pub enum BatchResponseOut {
    Replies(Replies),
    Message(pb::BatchResponse),
}

impl Message for BatchResponseOut {
    fn encode_raw(&self, buf: &mut impl BufMut) {
        match self {
            Self::Replies(r) => {
                encode_key(tag::BATCH_RESPONSE_REPLIES, WireType::LengthDelimited, buf);
                encode_varint(r.len() as u64, buf);
                for reply in r.as_slice() {
                    reply.encode(buf);
                }
            }
            Self::Message(m) => m.encode_raw(buf),
        }
    }

    /// Only clients read replies (with the generated type); were one read here, it would be
    /// read as the generated message.
    fn merge_field(
        &mut self,
        tag: u32,
        wire_type: WireType,
        buf: &mut impl Buf,
        ctx: DecodeContext,
    ) -> Result<(), DecodeError> {
        if let Self::Replies(r) = self {
            *self = Self::Message(r.to_message());
        }
        match self {
            Self::Message(m) => m.merge_field(tag, wire_type, buf, ctx),
            Self::Replies(_) => Ok(()),
        }
    }

    fn encoded_len(&self) -> usize {
        match self {
            Self::Replies(r) => message_len(tag::BATCH_RESPONSE_REPLIES, r.len()),
            Self::Message(m) => m.encoded_len(),
        }
    }

    fn clear(&mut self) {
        *self = Self::Message(pb::BatchResponse::default());
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn state(seq: u64, t_s: f64, q: Vec<f64>, qd: Vec<f64>, restart: bool) -> pb::StateSample {
        pb::StateSample {
            seq,
            t_s,
            q_rad: q,
            qd_rad_s: qd,
            restart,
        }
    }

    fn any_state() -> impl Strategy<Value = pb::StateSample> {
        (
            prop_oneof![Just(0u64), any::<u64>()],
            prop_oneof![Just(0.0), Just(-0.0), any::<f64>()],
            proptest::collection::vec(any::<f64>(), 0..8),
            proptest::collection::vec(any::<f64>(), 0..8),
            any::<bool>(),
        )
            .prop_map(|(seq, t, q, qd, r)| state(seq, t, q, qd, r))
    }

    fn any_control_request() -> impl Strategy<Value = pb::ControlRequest> {
        use pb::control_request::Msg;
        prop_oneof![
            Just(None),
            "[a-z0-9]{0,8}".prop_map(|id| Some(Msg::Attach(pb::Attach { session_id: id }))),
            Just(Some(Msg::Trajectory(pb::TrajectoryUpdate::default()))),
            any_state().prop_map(|s| Some(Msg::State(s))),
            any_state().prop_map(|s| Some(Msg::State(s))),
        ]
        .prop_map(|msg| pb::ControlRequest { msg })
    }

    fn any_batch_request() -> impl Strategy<Value = pb::BatchRequest> {
        use pb::batch_request::Msg;
        let sample = || {
            (0u32..70, proptest::option::weighted(0.9, any_state()))
                .prop_map(|(session, state)| pb::BatchSample { session, state })
        };
        prop_oneof![
            Just(None),
            proptest::collection::vec("[a-z]{1,4}", 0..3)
                .prop_map(|ids| Some(Msg::Attach(pb::BatchAttach { session_ids: ids }))),
            proptest::collection::vec(sample(), 0..70)
                .prop_map(|samples| Some(Msg::Samples(pb::SampleBatch { samples }))),
            proptest::collection::vec(sample(), 0..5)
                .prop_map(|samples| Some(Msg::Samples(pb::SampleBatch { samples }))),
        ]
        .prop_map(|msg| pb::BatchRequest { msg })
    }

    fn any_output() -> impl Strategy<Value = (Command, usize)> {
        let f = || prop_oneof![Just(0.0), Just(-0.0), any::<f64>()];
        (
            (prop_oneof![Just(0u64), any::<u64>()], f(), f()),
            prop_oneof![Just(0u32), any::<u32>()],
            proptest::array::uniform7(f()),
            proptest::array::uniform7(f()),
            proptest::array::uniform7(f()),
            proptest::array::uniform7(f()),
            proptest::array::uniform7(any::<bool>()),
            0usize..=MAX_JOINTS,
        )
            .prop_map(
                |((seq, t_s, deadline_s), missed, tau, e, s, k, clipped, dof)| {
                    let cmd = Command {
                        seq,
                        t_s,
                        deadline_s,
                        missed_periods: missed,
                        control: ControlOutput {
                            tau_nm: tau,
                            e_rad: e,
                            s,
                            k_star: k,
                            clipped,
                        },
                        ..Command::default()
                    };
                    (cmd, dof)
                },
            )
    }

    /// The bytes prost gives the same request, decoded as the generated type and encoded again
    /// (so NaNs compare by their bits), or the fact that prost refuses it.
    fn via_prost<M: Message + Default>(bytes: &[u8]) -> Option<Vec<u8>> {
        M::decode(bytes).ok().map(|m| m.encode_to_vec())
    }

    /// Reads `bytes` through the pool twice — from one slice (the contiguous path, as in the
    /// server) and from two slices chained at `split` (prost's reads through a `Buf` in pieces) —
    /// and returns what was read, encoded as the generated message, or None where refused.
    fn read_both_ways<M: HotRequest>(bytes: &[u8], split: prop::sample::Index) -> Option<Vec<u8>> {
        let whole = Pooled::<M>::decode(bytes).map(|m| m.0.encode_to_vec()).ok();
        let (a, b) = bytes.split_at(split.index(bytes.len() + 1));
        let pieces = Pooled::<M>::decode(a.chain(b))
            .map(|m| m.0.encode_to_vec())
            .ok();
        assert_eq!(whole, pieces, "read whole and in pieces at {}", a.len());
        whole
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(300))]

        /// Any run of requests, concatenated (protobuf's merge: a second state merges into the
        /// first, another member replaces it) and read through the pool one after another,
        /// reads exactly as prost reads it.
        #[test]
        fn control_requests_read_as_prost_reads_them(
            messages in proptest::collection::vec(
                proptest::collection::vec(any_control_request(), 1..4), 1..6),
            split in any::<prop::sample::Index>(),
        ) {
            for parts in messages {
                let bytes: Vec<u8> = parts.iter().flat_map(|m| m.encode_to_vec()).collect();
                let ours = read_both_ways::<pb::ControlRequest>(&bytes, split);
                prop_assert_eq!(ours, via_prost::<pb::ControlRequest>(&bytes));
            }
        }

        #[test]
        fn batch_requests_read_as_prost_reads_them(
            messages in proptest::collection::vec(
                proptest::collection::vec(any_batch_request(), 1..3), 1..5),
            split in any::<prop::sample::Index>(),
        ) {
            for parts in messages {
                let bytes: Vec<u8> = parts.iter().flat_map(|m| m.encode_to_vec()).collect();
                let ours = read_both_ways::<pb::BatchRequest>(&bytes, split);
                prop_assert_eq!(ours, via_prost::<pb::BatchRequest>(&bytes));
            }
        }

        /// Damaged input: refused where prost refuses it, read alike where prost reads it.
        #[test]
        fn damaged_requests_are_refused_where_prost_refuses_them(
            m in any_batch_request(),
            c in any_control_request(),
            cut in any::<prop::sample::Index>(),
            flip in any::<(prop::sample::Index, u8)>(),
            split in any::<prop::sample::Index>(),
        ) {
            for bytes in [m.encode_to_vec(), c.encode_to_vec()] {
                if bytes.is_empty() {
                    continue;
                }
                let mut damaged = vec![bytes[..cut.index(bytes.len())].to_vec(), bytes.clone()];
                damaged[1][flip.0.index(bytes.len())] ^= flip.1 | 1;
                for d in damaged {
                    let ours = read_both_ways::<pb::BatchRequest>(&d, split);
                    prop_assert_eq!(ours, via_prost::<pb::BatchRequest>(&d));
                    let ours = read_both_ways::<pb::ControlRequest>(&d, split);
                    prop_assert_eq!(ours, via_prost::<pb::ControlRequest>(&d));
                }
            }
        }

        /// A torque written from the core's arrays is byte for byte what prost writes for the
        /// message `convert::torque` builds.
        #[test]
        fn torques_are_written_as_prost_writes_them((cmd, dof) in any_output()) {
            let out = TorqueOut::new(&cmd, dof);
            let generated = crate::wire::convert::torque(&cmd, dof);
            prop_assert_eq!(out.to_message().encode_to_vec(), generated.encode_to_vec());
            let ours = ControlResponseOut::Torque(out);
            let theirs = pb::ControlResponse {
                msg: Some(pb::control_response::Msg::Torque(generated)),
            };
            prop_assert_eq!(ours.encoded_len(), theirs.encoded_len());
            prop_assert_eq!(ours.encode_to_vec(), theirs.encode_to_vec());
        }

        #[test]
        fn reply_batches_are_written_as_prost_writes_them(
            replies in proptest::collection::vec(
                (0u32..3, any_output(), any::<bool>(), "[a-z]{0,6}"), 0..70),
        ) {
            let mut r = Replies::new();
            for (session, (cmd, dof), is_event, text) in replies {
                let reply = if is_event {
                    ReplyOut::Event(pb::Event { kind: 2, message: text.clone(), field: text, seq: cmd.seq })
                } else {
                    ReplyOut::Torque(TorqueOut::new(&cmd, dof))
                };
                r.push(BatchReplyOut { session, reply });
            }
            let theirs = r.to_message();
            let ours = BatchResponseOut::Replies(r);
            prop_assert_eq!(ours.encoded_len(), theirs.encoded_len());
            prop_assert_eq!(ours.encode_to_vec(), theirs.encode_to_vec());
        }
    }

    /// A varint of `v` written with `pad` extra bytes (a non-minimal form prost accepts), at
    /// most ten in all.
    fn padded_varint(v: u64, pad: usize) -> Vec<u8> {
        let mut out = Vec::new();
        encode_varint(v, &mut out);
        let pad = pad.min(10 - out.len());
        if pad > 0 {
            *out.last_mut().unwrap() |= 0x80;
            out.extend(std::iter::repeat_n(0x80, pad - 1));
            out.push(0);
        }
        out
    }

    /// One `StateSample` field in any form prost reads: as prost writes it, with padded
    /// varints, joints unpacked, or a field the message does not have.
    fn any_state_field() -> impl Strategy<Value = Vec<u8>> {
        let key = |tag: u32, wire_type: WireType| {
            let mut k = Vec::new();
            encode_key(tag, wire_type, &mut k);
            k
        };
        let doubles = proptest::collection::vec(any::<f64>(), 0..5);
        (0..10u8, any::<u64>(), 0usize..4, doubles, 6u32..40).prop_map(
            move |(kind, v, pad, joints, unknown)| {
                let f = f64::from_bits(v).to_le_bytes();
                let packed = |tag| {
                    let mut out = key(tag, WireType::LengthDelimited);
                    out.extend(padded_varint(8 * joints.len() as u64, pad));
                    joints.iter().for_each(|j| out.extend(j.to_le_bytes()));
                    out
                };
                let mut out;
                match kind {
                    0 | 6 => {
                        out = key(if kind == 0 { 1 } else { 5 }, WireType::Varint);
                        out.extend(padded_varint(v, pad));
                    }
                    1 | 3 | 5 => {
                        out = key(u32::from(kind / 2 + 2), WireType::SixtyFourBit);
                        out.extend(f);
                    }
                    2 => out = packed(3),
                    4 => out = packed(4),
                    7 => {
                        out = key(unknown, WireType::Varint);
                        out.extend(padded_varint(v, pad));
                    }
                    8 => {
                        out = key(unknown, WireType::LengthDelimited);
                        out.extend(padded_varint(8, pad));
                        out.extend(f);
                    }
                    _ => {
                        out = key(unknown, WireType::ThirtyTwoBit);
                        out.extend(&f[..4]);
                    }
                }
                out
            },
        )
    }

    /// `body` as field `tag` (length-delimited).
    fn field(tag: u32, body: &[u8]) -> Vec<u8> {
        let mut out = Vec::new();
        encode_key(tag, WireType::LengthDelimited, &mut out);
        encode_varint(body.len() as u64, &mut out);
        out.extend(body);
        out
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(500))]

        /// A state sample in any form prost reads — its own, padded varints, unpacked joints,
        /// unknown fields, in any order, a scalar repeated — reads as prost reads it, in a
        /// Control request and in a batch, whole and in pieces.
        #[test]
        fn a_state_in_any_form_reads_as_prost_reads_it(
            fields in proptest::collection::vec(any_state_field(), 0..8),
            session in 0u32..300,
            split in any::<prop::sample::Index>(),
        ) {
            let body: Vec<u8> = fields.concat();
            let control = field(tag::CONTROL_REQUEST_STATE, &body);
            let ours = read_both_ways::<pb::ControlRequest>(&control, split);
            prop_assert!(ours.is_some());
            prop_assert_eq!(ours, via_prost::<pb::ControlRequest>(&control));
            let mut sample = Vec::new();
            prost::encoding::uint32::encode(tag::BATCH_SAMPLE_SESSION, &session, &mut sample);
            sample.extend(field(tag::BATCH_SAMPLE_STATE, &body));
            let batch = field(
                tag::BATCH_REQUEST_SAMPLES,
                &field(tag::SAMPLE_BATCH_SAMPLES, &sample),
            );
            let ours = read_both_ways::<pb::BatchRequest>(&batch, split);
            prop_assert!(ours.is_some());
            prop_assert_eq!(ours, via_prost::<pb::BatchRequest>(&batch));
        }
    }

    /// The longest torque fills the stack buffer it is written through exactly (so the bound is
    /// the true one, and a field added to the message without it overflows here first).
    #[test]
    fn the_longest_torque_fills_its_buffer_exactly() {
        let cmd = Command {
            seq: u64::MAX,
            t_s: 1.0,
            deadline_s: 1.0,
            missed_periods: u32::MAX,
            control: ControlOutput {
                tau_nm: [1.0; MAX_JOINTS],
                e_rad: [1.0; MAX_JOINTS],
                s: [1.0; MAX_JOINTS],
                k_star: [1.0; MAX_JOINTS],
                clipped: [true; MAX_JOINTS],
            },
            ..Command::default()
        };
        let out = TorqueOut::new(&cmd, MAX_JOINTS);
        assert_eq!(out.len(), MAX_TORQUE_BODY);
        let generated = crate::wire::convert::torque(&cmd, MAX_JOINTS);
        assert_eq!(generated.encoded_len(), MAX_TORQUE_BODY);
        let mut body = BodyWriter::new();
        out.write_body(&mut body);
        assert_eq!(body.len, MAX_TORQUE_BODY);
        let mut ours = Vec::new();
        out.encode(tag::CONTROL_RESPONSE_TORQUE, &mut ours);
        let theirs = pb::ControlResponse {
            msg: Some(pb::control_response::Msg::Torque(generated)),
        };
        assert_eq!(ours, theirs.encode_to_vec());
    }

    fn control_state_bytes(q: &[f64]) -> Vec<u8> {
        pb::ControlRequest {
            msg: Some(pb::control_request::Msg::State(state(
                1,
                0.5,
                q.to_vec(),
                q.to_vec(),
                false,
            ))),
        }
        .encode_to_vec()
    }

    fn q_buffer(m: &ControlRequestIn) -> *const f64 {
        match &m.0.msg {
            Some(pb::control_request::Msg::State(s)) => s.q_rad.as_ptr(),
            _ => std::ptr::null(),
        }
    }

    #[test]
    fn a_dropped_state_lends_its_buffers_to_the_next() {
        // On a thread of its own, so no other test's buffers are in its pool.
        std::thread::spawn(|| {
            let bytes = control_state_bytes(&[0.1, 0.2, 0.3, 0.4]);
            let first = ControlRequestIn::decode(bytes.as_slice()).expect("valid");
            let buffer = q_buffer(&first);
            drop(first);
            let second = ControlRequestIn::decode(bytes.as_slice()).expect("valid");
            assert_eq!(
                q_buffer(&second),
                buffer,
                "the second state reuses the first's q_rad"
            );
            // While the second is held, a third gets a buffer of its own.
            let third = ControlRequestIn::decode(bytes.as_slice()).expect("valid");
            assert_ne!(q_buffer(&third), buffer);
            assert_eq!(third.0, second.0);
        })
        .join()
        .expect("test thread");
    }

    #[test]
    fn a_dropped_batch_lends_its_list_and_states_to_the_next() {
        std::thread::spawn(|| {
            let samples = (0..50)
                .map(|i| pb::BatchSample {
                    session: i,
                    state: Some(state(u64::from(i), 1.0, vec![0.1; 4], vec![], false)),
                })
                .collect();
            let bytes = pb::BatchRequest {
                msg: Some(pb::batch_request::Msg::Samples(pb::SampleBatch { samples })),
            }
            .encode_to_vec();
            let buffers = |m: &BatchRequestIn| -> Vec<*const f64> {
                let Some(pb::batch_request::Msg::Samples(b)) = &m.0.msg else {
                    return Vec::new();
                };
                b.samples
                    .iter()
                    .map(|s| {
                        s.state
                            .as_ref()
                            .map_or(std::ptr::null(), |s| s.q_rad.as_ptr())
                    })
                    .collect()
            };
            let first = BatchRequestIn::decode(bytes.as_slice()).expect("valid");
            let mut before = buffers(&first);
            drop(first);
            let second = BatchRequestIn::decode(bytes.as_slice()).expect("valid");
            let mut after = buffers(&second);
            assert_eq!(after.len(), 50);
            before.sort();
            after.sort();
            assert_eq!(
                after, before,
                "the second batch's states are the first's buffers"
            );
        })
        .join()
        .expect("test thread");
    }

    #[test]
    fn a_reply_list_goes_back_to_the_pool_when_written() {
        std::thread::spawn(|| {
            let cmd = Command::default();
            let mut r = Replies::new();
            for session in 0..50 {
                r.push(BatchReplyOut {
                    session,
                    reply: ReplyOut::Torque(TorqueOut::new(&cmd, 4)),
                });
            }
            let list = r.as_slice().as_ptr();
            let out = BatchResponseOut::Replies(r);
            let _bytes = out.encode_to_vec();
            drop(out);
            let next = Replies::new();
            assert_eq!(next.as_slice().as_ptr(), list);
            assert!(next.as_slice().is_empty());
        })
        .join()
        .expect("test thread");
    }

    #[test]
    fn the_pools_keep_a_bounded_number() {
        std::thread::spawn(|| {
            let held: Vec<_> = (0..KEEP_STATES + 10)
                .map(|_| {
                    ControlRequestIn::decode(control_state_bytes(&[1.0]).as_slice()).expect("valid")
                })
                .collect();
            drop(held);
            assert_eq!(STATES.with(|p| p.borrow().len()), KEEP_STATES);
            let lists: Vec<_> = (0..KEEP_LISTS + 3).map(|_| Replies::new()).collect();
            drop(lists);
            assert_eq!(REPLY_LISTS.with(|p| p.borrow().len()), KEEP_LISTS);
            // Outsized buffers are freed, not kept.
            STATES.with(|p| p.borrow_mut().clear());
            let big = vec![0.5; KEEP_JOINTS + 1];
            drop(ControlRequestIn::decode(control_state_bytes(&big).as_slice()).expect("valid"));
            assert_eq!(STATES.with(|p| p.borrow().len()), 0);
            drop(
                ControlRequestIn::decode(control_state_bytes(&[0.5; 4]).as_slice()).expect("valid"),
            );
            assert_eq!(STATES.with(|p| p.borrow().len()), 1);
            REPLY_LISTS.with(|p| p.borrow_mut().clear());
            let mut r = Replies::new();
            for session in 0..=KEEP_ENTRIES as u32 {
                r.push(BatchReplyOut {
                    session,
                    reply: ReplyOut::Event(pb::Event::default()),
                });
            }
            drop(r);
            assert_eq!(REPLY_LISTS.with(|p| p.borrow().len()), 0);
        })
        .join()
        .expect("test thread");
    }
}

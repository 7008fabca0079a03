//! Shards held through leases (issue 20): a worker started with `--shards N` takes the first
//! free shard of N and renews its lease every third of the lease's time; the lease of a
//! worker that died expires, and a waiting worker takes the shard over. A worker whose
//! renewal fails has lost its shard (it was too slow and another holds it now) and stops.
//!
//! The leases are messages in the JetStream stream `KILN_KEY_LEASES` (subject
//! `kiln.KEY.leases.I` for shard I, one message a subject, `max_age` the lease's time),
//! written with compare-and-set on the subject's last sequence: taking a shard expects none
//! (0), renewing expects the holder's own last message. This is what a JetStream key-value
//! bucket does underneath; its client API is not used because the nats-server of Debian 12
//! (2.9) answers its bucket creation in a form async-nats 0.46 does not read.

use crate::atlas::shard::Shard;
use async_nats::jetstream::{self, message::PublishMessage, stream};
use std::time::{Duration, Instant};

/// A shard this worker holds.
pub struct Lease {
    js: jetstream::Context,
    subject: String,
    stream: String,
    worker: String,
    /// Stream sequence of this worker's last lease message.
    sequence: u64,
    renewed: Instant,
    every: Duration,
    pub shard: Shard,
}

/// Publishes a lease message expecting the subject's last sequence to be `expected`;
/// returns the new message's sequence, or None where another holds the subject.
async fn put(
    js: &jetstream::Context,
    subject: &str,
    worker: &str,
    expected: u64,
) -> Result<Option<u64>, String> {
    let message = PublishMessage::build()
        .payload(worker.to_string().into())
        .expected_last_subject_sequence(expected);
    let ack = js
        .send_publish(subject.to_string(), message)
        .await
        .map_err(|e| e.to_string())?;
    Ok(ack.await.ok().map(|a| a.sequence))
}

impl Lease {
    /// Waits for a free shard of `count` and takes it, with a lease of `ttl`. `worker`
    /// names the holder.
    pub async fn acquire(
        js: &jetstream::Context,
        log_key: &str,
        count: u32,
        ttl: Duration,
        worker: &str,
    ) -> Result<Lease, String> {
        let stream = format!("KILN_{log_key}_LEASES");
        js.get_or_create_stream(stream::Config {
            name: stream.clone(),
            subjects: vec![format!("kiln.{log_key}.leases.*")],
            max_messages_per_subject: 1,
            max_age: ttl,
            storage: stream::StorageType::Memory,
            description: Some("which kiln worker bakes which shard".into()),
            ..Default::default()
        })
        .await
        .map_err(|e| format!("opening the lease stream: {e}"))?;
        loop {
            for index in 0..count {
                let subject = format!("kiln.{log_key}.leases.{index}");
                if let Some(sequence) = put(js, &subject, worker, 0).await? {
                    return Ok(Lease {
                        js: js.clone(),
                        subject,
                        stream,
                        worker: worker.to_string(),
                        sequence,
                        renewed: Instant::now(),
                        every: ttl / 3,
                        shard: Shard::new(index, count)?,
                    });
                }
            }
            // Every shard is held: wait for one to come free.
            tokio::time::sleep(ttl / 4).await;
        }
    }

    /// Renews the lease; an error where it was lost.
    async fn renew(&mut self) -> Result<(), String> {
        match put(&self.js, &self.subject, &self.worker, self.sequence).await? {
            Some(sequence) => {
                self.sequence = sequence;
                self.renewed = Instant::now();
                Ok(())
            }
            None => Err(format!(
                "shard {} of {}: the lease was lost; another worker bakes it now",
                self.shard.index, self.shard.count
            )),
        }
    }

    /// Keeps the lease on a task of its own, renewing it every third of its time whatever
    /// the engine is doing (a step blocks its thread for as long as it takes).
    pub fn hold(mut self) -> Holder {
        let lost = std::sync::Arc::new(std::sync::Mutex::new(None));
        let (stop, mut stopped) = tokio::sync::oneshot::channel::<()>();
        let flag = lost.clone();
        let task = tokio::spawn(async move {
            loop {
                let due = self.every.saturating_sub(self.renewed.elapsed());
                tokio::select! {
                    _ = &mut stopped => {
                        self.release().await;
                        return;
                    }
                    _ = tokio::time::sleep(due) => {
                        if let Err(e) = self.renew().await {
                            *flag.lock().unwrap() = Some(e);
                            return;
                        }
                    }
                }
            }
        });
        Holder {
            lost,
            stop: Some(stop),
            task,
        }
    }

    /// Gives the shard up at once (a worker that stops cleanly).
    async fn release(self) {
        if let Ok(s) = self.js.get_stream(&self.stream).await {
            let _ = s.delete_message(self.sequence).await;
        }
    }
}

/// A lease kept by its own task.
pub struct Holder {
    lost: std::sync::Arc<std::sync::Mutex<Option<String>>>,
    stop: Option<tokio::sync::oneshot::Sender<()>>,
    task: tokio::task::JoinHandle<()>,
}

impl Holder {
    /// Why the lease was lost, if it was.
    pub fn lost(&self) -> Option<String> {
        self.lost.lock().unwrap().clone()
    }

    /// Gives the shard up and waits until that is done.
    pub async fn release(mut self) {
        if let Some(stop) = self.stop.take() {
            let _ = stop.send(());
        }
        let _ = (&mut self.task).await;
    }
}

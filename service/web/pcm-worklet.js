// Live mode's microphone tap: hands each 128-sample render quantum (mono, the AudioContext's rate,
// 16 kHz on this page) to the page, which batches it into 100 ms PCM frames for /v1/stream.
class PcmTap extends AudioWorkletProcessor {
  process(inputs) {
    const ch = inputs[0] && inputs[0][0];
    if (ch) this.port.postMessage(ch.slice(0));
    return true;
  }
}
registerProcessor('pcm-tap', PcmTap);

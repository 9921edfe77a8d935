// Following one hybrid run: GET /api/hybrid/runs/{id} and its new step records
// (/steps?after=K) about twice a second while the page is visible. It pauses while the
// page is hidden and stops once the run has ended and every committed step has come.

const POLL_MS = 500;
const STEPS_PAGE = 1000;                 // records per request
export const ENDED = new Set(["done", "aborted", "failed"]);

export class RunFollower {
  /**
   * @param {object} api core/api.js
   * @param {number} runId
   * @param {object} handlers
   * @param {(run: object) => void} handlers.onRun the run as the server has it now
   * @param {(records: object[]) => void} handlers.onSteps new step records, in index order
   * @param {(error: Error) => void} handlers.onError a failed request (polling goes on)
   */
  constructor(api, runId, { onRun, onSteps, onError }) {
    this.api = api;
    this.runId = runId;
    this.handlers = { onRun, onSteps, onError };
    this.received = 0;              // step records received
    this.lastIndex = null;          // index of the last one
    this.timer = 0;
    this.busy = false;
    this.ended = false;
    this.stopped = false;
    this.onVisibility = () => (document.hidden ? this.clearTimer() : this.poll());
    document.addEventListener("visibilitychange", this.onVisibility);
    this.poll();
  }

  /** Poll now (after an action on the run), unless a poll is under way or the run has ended. */
  async poll() {
    if (this.busy || this.stopped || this.ended) return;
    this.clearTimer();
    this.busy = true;
    try {
      const run = await this.api.get(`/api/hybrid/runs/${this.runId}`);
      if (this.stopped) return;
      this.handlers.onRun(run);
      await this.fetchSteps(run.step);
      this.ended = ENDED.has(run.status) && this.received >= run.step;
    } catch (error) {
      if (!this.stopped) this.handlers.onError(error);
    } finally {
      this.busy = false;
      this.schedule();
    }
  }

  async fetchSteps(committed) {
    while (this.received < committed && !this.stopped) {
      const after = this.lastIndex === null ? "" : `after=${this.lastIndex}&`;
      const page = await this.api.get(`/api/hybrid/runs/${this.runId}/steps?${after}limit=${STEPS_PAGE}`);
      if (this.stopped || !page.items.length) return;
      this.lastIndex = page.items[page.items.length - 1].index;
      this.received += page.items.length;
      this.handlers.onSteps(page.items);
    }
  }

  schedule() {
    if (!this.stopped && !this.ended && !document.hidden) this.timer = setTimeout(() => this.poll(), POLL_MS);
  }

  clearTimer() {
    clearTimeout(this.timer);
    this.timer = 0;
  }

  stop() {
    this.stopped = true;
    this.clearTimer();
    document.removeEventListener("visibilitychange", this.onVisibility);
  }
}

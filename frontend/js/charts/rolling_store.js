// A fixed-capacity rolling store of named numeric columns (a ring over Float64Arrays):
// push one row per telemetry sample, read the newest n rows in time order as uPlot data.

export class RollingStore {
  /**
   * @param {string[]} columns column names, e.g. ["time", "stroke.X1", ...]
   * @param {number} capacity rows kept (the oldest are overwritten)
   */
  constructor(columns, capacity) {
    if (!(capacity >= 2)) throw new Error("a rolling store keeps at least 2 rows");
    this.columns = columns;
    this.capacity = capacity;
    this.index = new Map(columns.map((name, i) => [name, i]));
    this.data = columns.map(() => new Float64Array(capacity));
    this.count = 0;     // rows pushed since the last clear
    this.version = 0;   // changes whenever the content does
  }

  /** Rows held now. */
  get length() {
    return Math.min(this.count, this.capacity);
  }

  /** Append one row: `row[i]` is column i (missing or non-finite values are stored as NaN). */
  push(row) {
    const slot = this.count % this.capacity;
    for (let i = 0; i < this.data.length; i++) {
      const v = row[i];
      this.data[i][slot] = typeof v === "number" && Number.isFinite(v) ? v : NaN;
    }
    this.count += 1;
    this.version += 1;
  }

  clear() {
    this.count = 0;
    this.version += 1;
  }

  /**
   * The newest `n` rows (all by default) of the named columns, oldest first, each a
   * plain array with NaN as null (uPlot draws null as a gap).
   * @param {string[]} names
   * @param {number} [n]
   * @returns {Array<Array<number|null>>}
   */
  window(names, n = this.capacity) {
    const rows = Math.min(n, this.length);
    const start = this.count - rows;
    return names.map((name) => {
      const column = this.data[this.index.get(name)];
      if (column === undefined) throw new Error(`no column ${name}`);
      const out = new Array(rows);
      for (let k = 0; k < rows; k++) {
        const v = column[(start + k) % this.capacity];
        out[k] = Number.isNaN(v) ? null : v;
      }
      return out;
    });
  }
}

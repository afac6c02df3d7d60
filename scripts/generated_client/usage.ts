/* A small client of the render service written against the types openapi-typescript generates from
   api/openapi.json (scripts/check_generated_client.sh compiles it with tsc --strict). It states what a client
   relies on: a wrong type, a missing key or status, or a key that appears where it does not belong in the
   document is a compile error here. */
import type { components, paths } from "./openapi";

type Schemas = components["schemas"];
type Job = Schemas["Job"];
type JobDetail = Schemas["JobDetail"];
type JobList = Schemas["JobList"];
type JobStatus = Schemas["JobStatus"];
type ErrorBody = Schemas["HTTPValidationError"];

// the operations answer with these models
type Json<T> = T extends { content: { "application/json": infer B } } ? B : never;
type GetJob = Json<paths["/v1/jobs/{job_id}"]["get"]["responses"][200]>;
type ListJobs = Json<paths["/v1/jobs"]["get"]["responses"][200]>;
type Submitted = Json<paths["/v1/jobs"]["post"]["responses"][201]>;
type Replayed = Json<paths["/v1/jobs"]["post"]["responses"][200]>;
type Claimed = Json<paths["/v1/internal/jobs/{job_id}/claim"]["post"]["responses"][200]>;
type Registered = Json<paths["/v1/internal/workers/{worker_id}"]["post"]["responses"][200]>;
type Refused = Json<paths["/v1/jobs/{job_id}"]["get"]["responses"][404]>;
const asDetail = (j: GetJob): JobDetail => j;
const asList = (l: ListJobs): JobList => l;
const asJob = (j: Submitted | Replayed): Job => j;
const asError = (e: Refused): ErrorBody => e;

// the statuses a client treats as the end (each must be a JobStatus of the document)
const FINAL: ReadonlySet<JobStatus> = new Set<JobStatus>(["succeeded", "failed", "canceled"]);

async function answer<T>(r: Response): Promise<T> {
  if (!r.ok) {
    const e = asError((await r.json()) as Refused);
    const lines: string[] = e.errors ?? [];
    throw new Error(`${r.status}: ${e.detail}${lines.length ? "\n" + lines.join("\n") : ""}`);
  }
  return (await r.json()) as T;
}

export async function getJob(base: string, id: string): Promise<JobDetail> {
  return asDetail(await answer<GetJob>(await fetch(`${base}/v1/jobs/${encodeURIComponent(id)}`)));
}

export async function submit(base: string, document: object): Promise<Job> {
  const r = await fetch(`${base}/v1/jobs`, { method: "POST", body: JSON.stringify(document),
                                             headers: { "Content-Type": "application/json" } });
  return asJob(await answer<Submitted>(r));
}

export function describe(job: JobDetail): string {
  const status: JobStatus = job.status;
  const progress: number = job.progress;
  const created: string = job.created_at;
  const finished: string | null = job.finished_at;
  const error: string | null = job.error;
  const attempts: number = job.attempts;
  const tags: string[] = job.tags;
  const outputs: Record<string, string> = job.outputs;
  const document: unknown = job.document;
  const predicted: number | undefined = job.budget?.predicted_ms;   // budget: null without a time budget
  const actual: number | null | undefined = job.budget?.actual_ms;
  const head = `${job.id} ${status} (attempt ${attempts} of ${job.max_attempts}, ${tags.join(",")}) ${created}`;
  if (!FINAL.has(status)) return `${head}: ${Math.round(progress * 100)} %`;
  return `${head} -> ${finished ?? "?"}: ${error ?? Object.keys(outputs).join(", ")}` +
    (predicted !== undefined ? ` (predicted ${predicted} ms, took ${actual ?? "?"} ms)` : "") +
    (typeof document === "object" ? "" : " (no document)");
}

export function page(list: JobList): [string[], string | null] {
  return [list.jobs.map((j: Job) => j.id), list.next_cursor];
}

export function posted(job: Job): number | undefined {
  // @ts-expect-error: a submission's answer has no document (only GET /v1/jobs/{id} does)
  const _document = job.document;
  return job.budget?.budget_ms;   // present only when a time budget was asked for
}

export function ended(batch: Schemas["Batch"]): number {
  return [...FINAL].reduce((n, s) => n + (batch.counts[s] ?? 0), 0);
}

export function lease(claim: Claimed, registration: Registered): [string, number, number, string[], number] {
  return [claim.job.id, claim.job.attempts, claim.lease_s, claim.assets.map((a) => a.url), registration.heartbeat_s];
}

export { asList };

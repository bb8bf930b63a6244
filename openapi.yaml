# The HTTP contract of the isomarch render service, exported from the app's own models and routes
# by `make openapi` (isomarch-server openapi): do not edit by hand. tests/contract diffs it against
# what the app serves, so a change to the API that was not exported fails there.
openapi: 3.1.0
info:
  title: isomarch
  description: Ray-traces implicit surfaces (metaballs around the vertices of a base mesh) with OpenCL
    and answers with OpenEXR frames. The scene document and its conventions are fixed by FIELD.md; every
    error has the one Error body.
  version: 0.1.0
paths:
  /v1/render:
    post:
      tags:
      - render
      summary: Render one frame of a scene to an OpenEXR file (or a PNG preview of it)
      operationId: renderFrame
      security:
      - bearerAuth: []
      responses:
        '200':
          description: 'The frame, as the Accept header asks. image/x-exr (the default, also for no Accept
            or */*): an OpenEXR file (scanline; R, G, B, A as half, Z and the channels asked for in render.channels
            as float32; header attributes software, chromaticities (Rec.709, D65) and colorInteropID lin_rec709_scene).
            image/png: a preview of the beauty, 8-bit sRGB RGB without alpha: the premultiplied R, G,
            B composited over black, each value clamped to [0, 1] and put through the sRGB transfer function;
            query parameter size makes it a thumbnail. Render statistics are in the headers.'
          content:
            image/x-exr:
              schema:
                type: string
                format: binary
            image/png:
              schema:
                type: string
                format: binary
          headers:
            ETag:
              description: content hash of the file (EXR or PNG)
              schema:
                type: string
            X-Isomarch-Stats:
              description: every render statistic, as one JSON object
              schema:
                type: string
            X-Isomarch-Queue-Seconds:
              description: time spent waiting for a device
              schema:
                type: number
            X-Isomarch-Encode-Seconds:
              description: time spent writing the file (EXR or PNG)
              schema:
                type: number
            X-Isomarch-Device:
              description: the OpenCL device that rendered the frame
              schema:
                type: string
            X-Isomarch-Method:
              description: '''grid'', ''march'' or ''segment'': the method that ran (render.method ''auto''
                resolved; X-Isomarch-Stats'' method_reason says why)'
              schema:
                type: string
            X-Isomarch-Prep-Seconds:
              description: host and device preparation time
              schema:
                type: number
            X-Isomarch-Render-Seconds:
              description: time in the render kernels
              schema:
                type: number
            X-Isomarch-Total-Seconds:
              description: the renderer's whole time
              schema:
                type: number
            X-Isomarch-Corners-Evaluated:
              description: field evaluations at grid corners (0 for march)
              schema:
                type: integer
            X-Isomarch-Corners-Dense:
              description: corners a dense grid would have evaluated
              schema:
                type: integer
            X-Isomarch-Bricks-Kept:
              description: grid bricks the surface may cross
              schema:
                type: integer
            X-Isomarch-Kernel-Spec:
              description: the -D defines of the kernel variant used
              schema:
                type: string
        '400':
          description: The body cannot be read (bad Content-Length, broken multipart).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '413':
          description: The body, the scene part or the mesh file is over its size limit (field and limit
            name which).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '415':
          description: The Content-Type is neither application/json nor multipart/form-data.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'The scene is invalid or over a limit: field names the offending field (e.g. camera.width),
            limit and setting the bound.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '406':
          description: 'The Accept header allows neither image/x-exr nor image/png (field: Accept).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '503':
          description: Every device is busy and the queue is full (or the wait passed queue_timeout_s).
            Retry after the number of seconds in Retry-After. A full queue is answered as soon as the
            body is read, so this may come before a 422 for the same body.
          headers:
            Retry-After:
              description: seconds to wait before retrying
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '504':
          description: The render ran past its time budget (setting render_timeout_s; limit gives it)
            and was stopped between kernel launches. The service goes on serving; lower the image size
            or the quality, or use /v1/render/check to see the cost.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      requestBody:
        required: true
        description: 'The scene document (application/json), or a multipart body with the scene document
          in part ''scene'' and an OBJ, PLY, NPY or NPZ file in part ''mesh'' whose points replace mesh.vertices
          (faces are ignored). Per-point radius and strength are read from PLY vertex properties (radius:
          ''radius'', ''pscale'' or ''scale''; strength: ''strength'' or ''density''; first present wins,
          case-insensitive), from NPY columns ((N, 3) positions, (N, 4) + radius, (N, 5) + radius and
          strength) and from NPZ arrays (''P'' or ''positions'' (N, 3), ''radius'' or ''pscale'' (N,),
          ''strength'' (N,)); OBJ gives positions only. A file''s per-point values replace the document''s
          single number for that attribute; a file attribute and a per-vertex list in the document for
          the same attribute is a 422 naming both; without the attribute in the file the document''s value
          applies.'
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/Scene'
            examples:
              minimal:
                summary: FIELD.md's minimal document, small
                value:
                  mesh:
                    vertices:
                    - - -0.4
                      - 0
                      - 0
                    - - 0.4
                      - 0
                      - 0
                    radius: 0.7
                    strength: 1.0
                  field:
                    falloff: soft
                    threshold: 0.3
                    noise:
                      amplitude: 0.2
                      frequency: 3.0
                      octaves: 2
                  camera:
                    position:
                    - 0
                    - 0
                    - 4
                    look_at:
                    - 0
                    - 0
                    - 0
                    fov_y_deg: 40
                    width: 32
                    height: 24
                  render:
                    grid:
                      resolution: 24
                    channels:
                    - N
          multipart/form-data:
            schema:
              type: object
              required:
              - scene
              properties:
                scene:
                  $ref: '#/components/schemas/Scene'
                mesh:
                  type: string
                  format: binary
                  description: OBJ ('v x y z' lines), PLY (ascii or binary), NPY or NPZ file (told apart
                    by content, never by file name)
              additionalProperties: false
            encoding:
              scene:
                contentType: application/json
              mesh:
                contentType: application/octet-stream
      parameters:
      - name: size
        in: query
        required: false
        description: 'With Accept: image/png, the preview''s longest side in pixels: the frame is shrunk
          to it (aspect ratio kept, the other side rounded, each preview pixel the area average of the
          frame''s linear pixels), never enlarged. Ignored for EXR.'
        schema:
          type: integer
          minimum: 1
          maximum: 4096
  /v1/render/check:
    post:
      tags:
      - render
      summary: Validate a scene and report what rendering it would cost, without rendering
      operationId: checkRender
      requestBody:
        description: 'The scene document (application/json), or a multipart body with the scene document
          in part ''scene'' and an OBJ, PLY, NPY or NPZ file in part ''mesh'' whose points replace mesh.vertices
          (faces are ignored). Per-point radius and strength are read from PLY vertex properties (radius:
          ''radius'', ''pscale'' or ''scale''; strength: ''strength'' or ''density''; first present wins,
          case-insensitive), from NPY columns ((N, 3) positions, (N, 4) + radius, (N, 5) + radius and
          strength) and from NPZ arrays (''P'' or ''positions'' (N, 3), ''radius'' or ''pscale'' (N,),
          ''strength'' (N,)); OBJ gives positions only. A file''s per-point values replace the document''s
          single number for that attribute; a file attribute and a per-vertex list in the document for
          the same attribute is a 422 naming both; without the attribute in the file the document''s value
          applies.'
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/Scene'
            examples:
              minimal:
                summary: FIELD.md's minimal document, small
                value:
                  mesh:
                    vertices:
                    - - -0.4
                      - 0
                      - 0
                    - - 0.4
                      - 0
                      - 0
                    radius: 0.7
                    strength: 1.0
                  field:
                    falloff: soft
                    threshold: 0.3
                    noise:
                      amplitude: 0.2
                      frequency: 3.0
                      octaves: 2
                  camera:
                    position:
                    - 0
                    - 0
                    - 4
                    look_at:
                    - 0
                    - 0
                    - 0
                    fov_y_deg: 40
                    width: 32
                    height: 24
                  render:
                    grid:
                      resolution: 24
                    channels:
                    - N
          multipart/form-data:
            schema:
              properties:
                scene:
                  $ref: '#/components/schemas/Scene'
                mesh:
                  type: string
                  format: binary
                  description: OBJ ('v x y z' lines), PLY (ascii or binary), NPY or NPZ file (told apart
                    by content, never by file name)
              type: object
              required:
              - scene
              additionalProperties: false
            encoding:
              scene:
                contentType: application/json
              mesh:
                contentType: application/octet-stream
        required: true
      responses:
        '200':
          description: The scene would be accepted; this is what rendering it costs.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/RenderCheck'
        '400':
          description: The body cannot be read (bad Content-Length, broken multipart).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '413':
          description: The body, the scene part or the mesh file is over its size limit (field and limit
            name which).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '415':
          description: The Content-Type is neither application/json nor multipart/form-data.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'The scene is invalid or over a limit: field names the offending field (e.g. camera.width),
            limit and setting the bound.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      security:
      - bearerAuth: []
  /v1/jobs:
    post:
      tags:
      - jobs
      summary: 'Submit an animation: a scene and one patch of it per frame'
      operationId: submitJob
      security:
      - bearerAuth: []
      parameters:
      - name: Idempotency-Key
        in: header
        required: false
        schema:
          description: 'a client-chosen key (printable ASCII, at most 200 characters): a resubmission
            with the same key and document gets the same job (200), never a second one'
          title: Idempotency-Key
          type: string
          minLength: 1
          maxLength: 200
          pattern: ^[\x21-\x7e]+$
        description: 'a client-chosen key (printable ASCII, at most 200 characters): a resubmission with
          the same key and document gets the same job (200), never a second one'
      responses:
        '201':
          description: The job, queued.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
          headers:
            Location:
              description: the job's URL, /v1/jobs/{job_id}
              schema:
                type: string
        '200':
          description: 'The Idempotency-Key was seen before with the same document: the job it made, unchanged
            (nothing new is queued).'
          headers:
            Location:
              description: the job's URL, /v1/jobs/{job_id}
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '400':
          description: The body cannot be read (bad Content-Length).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '409':
          description: 'The Idempotency-Key was used before with another document (field: Idempotency-Key).
            A key names one submission; use a new key for a new job.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '413':
          description: The job document is larger than max_body_bytes (limit and setting say so).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '415':
          description: The Content-Type is not application/json.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'The document (or the Idempotency-Key) is invalid, or one frame''s scene is invalid
            or over a render limit. For a frame, field is ''frames.<k>.<field of the scene>'' (k its index
            in the document, e.g. frames.17.camera.width) and the message starts with ''frame <n>: ''
            (n its number, first_frame + k); a stored mesh file that is not stored (or was deleted meanwhile)
            is refused at frames.<k>.mesh.file (scene.mesh.file when the scene names it); more frames
            than max_job_frames, or frames whose check takes more than max_job_expanded_bytes of work
            (see JobDocument), are refused with code limit_exceeded, that limit and setting. A track whose
            path names no scene member is refused at animate.tracks.<i>.path.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '507':
          description: 'Insufficient Storage: the server''s disk (its job store or its frames) is full,
            so the change could not be written and nothing was changed (code insufficient_storage). Try
            again after Retry-After seconds; GET /v1/health says ''degraded'' meanwhile.'
          headers:
            Retry-After:
              description: seconds to wait before trying again
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      requestBody:
        required: true
        description: 'The job document: a scene (the Scene document of POST /v1/render), and ''frames''
          (one JSON merge patch of the scene per frame, RFC 7396) and/or ''animate'' (count frames whose
          values move linearly along tracks). Every frame''s scene is validated, and checked against the
          render limits, before the job is accepted: the scene once, each frame''s patch against it, within
          max_job_frames and max_job_expanded_bytes.'
        content:
          application/json:
            schema:
              $ref: '#/components/schemas/JobDocument'
            examples:
              turntable:
                summary: three frames of the minimal document, the camera moving
                value:
                  name: turntable
                  scene:
                    mesh:
                      vertices:
                      - - -0.4
                        - 0
                        - 0
                      - - 0.4
                        - 0
                        - 0
                      radius: 0.7
                    field:
                      falloff: soft
                      threshold: 0.3
                    camera:
                      position:
                      - 0
                      - 0
                      - 4
                      look_at:
                      - 0
                      - 0
                      - 0
                      fov_y_deg: 40
                      width: 32
                      height: 24
                    render:
                      grid:
                        resolution: 16
                  frames:
                  - {}
                  - camera:
                      position:
                      - 1
                      - 0
                      - 4
                  - camera:
                      position:
                      - 2
                      - 0
                      - 4
    get:
      tags:
      - jobs
      summary: Jobs, newest first, optionally of one state
      operationId: listJobs
      security:
      - bearerAuth: []
      parameters:
      - name: state
        in: query
        required: false
        schema:
          description: only jobs in this state
          title: State
          $ref: '#/components/schemas/JobState'
        description: only jobs in this state
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 1000
          minimum: 1
          description: jobs per page
          default: 100
          title: Limit
        description: jobs per page
      - name: offset
        in: query
        required: false
        schema:
          type: integer
          maximum: 2147483647
          minimum: 0
          description: jobs to skip
          default: 0
          title: Offset
        description: jobs to skip
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/JobList'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: state is not a job state, or limit or offset is out of range.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/jobs/{job_id}:
    get:
      tags:
      - jobs
      summary: 'A job: its state, progress and every frame'
      operationId: fetchJob
      security:
      - bearerAuth: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: the job's id, as POST /v1/jobs gave it
          title: Job Id
        description: the job's id, as POST /v1/jobs gave it
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No job with that id (or it was deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: job_id is not a job id (1 to 64 letters, digits, '_' or '-').
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
    delete:
      tags:
      - jobs
      summary: Cancel a job and remove it, its events and its frames
      operationId: deleteJob
      security:
      - bearerAuth: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: the job's id, as POST /v1/jobs gave it
          title: Job Id
        description: the job's id, as POST /v1/jobs gave it
      responses:
        '204':
          description: The job is canceled and removed, with its events and its files.
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No job with that id (or it was deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: job_id is not a job id (1 to 64 letters, digits, '_' or '-').
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '507':
          description: 'Insufficient Storage: the server''s disk (its job store or its frames) is full,
            so the change could not be written and nothing was changed (code insufficient_storage). Try
            again after Retry-After seconds; GET /v1/health says ''degraded'' meanwhile.'
          headers:
            Retry-After:
              description: seconds to wait before trying again
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/jobs/{job_id}/frames/{frame}:
    get:
      tags:
      - jobs
      summary: One frame of a job, as an OpenEXR file (or a PNG preview of it), once it is done
      operationId: fetchJobFrame
      security:
      - bearerAuth: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: the job's id, as POST /v1/jobs gave it
          title: Job Id
        description: the job's id, as POST /v1/jobs gave it
      - name: frame
        in: path
        required: true
        schema:
          type: integer
          description: 'the frame number: the job''s first_frame plus the frame''s index in the document
            (from 0 by default; /frames/1001 is the first frame of a job with first_frame 1001)'
          title: Frame
        description: 'the frame number: the job''s first_frame plus the frame''s index in the document
          (from 0 by default; /frames/1001 is the first frame of a job with first_frame 1001)'
      - name: If-None-Match
        in: header
        required: false
        schema:
          title: If-None-Match
          type: string
      - name: size
        in: query
        required: false
        description: 'With Accept: image/png, the preview''s longest side in pixels: the frame is shrunk
          to it (aspect ratio kept, the other side rounded, each preview pixel the area average of the
          frame''s linear pixels), never enlarged. Ignored for EXR.'
        schema:
          type: integer
          minimum: 1
          maximum: 4096
      responses:
        '200':
          description: The frame's OpenEXR file, as the worker wrote it; or, when Accept ranks image/png
            higher, a tone-mapped sRGB PNG preview of its beauty (what POST /v1/render answers for image/png),
            shrunk to the query parameter size if given.
          content:
            image/x-exr:
              schema:
                type: string
                format: binary
            image/png:
              schema:
                type: string
                format: binary
          headers:
            ETag:
              description: the SHA-256 of the EXR file, quoted; for a PNG preview the same hash with '-png'
                and the size (or 'full') after it
              schema:
                type: string
            X-Isomarch-Frame:
              description: the frame number
              schema:
                type: integer
        '304':
          description: 'If-None-Match names the frame''s ETag: the file has not changed.'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No job with that id, or the job has no frame with that number.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '406':
          description: 'The Accept header allows neither image/x-exr nor image/png (field: Accept).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '409':
          description: 'The frame is not done: the message and X-Isomarch-Frame-State give its state (queued,
            running, failed or canceled). Retry-After is set while it is queued or running; a failed or
            canceled frame comes back with POST /v1/jobs/{job_id}/retry.'
          headers:
            Retry-After:
              description: seconds to wait before asking again
              schema:
                type: integer
            X-Isomarch-Frame-State:
              description: the frame's state
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: job_id is not a job id, frame is not an integer, or size is out of range.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/jobs/{job_id}/frames:
    get:
      tags:
      - jobs
      summary: Every frame of a job as a multipart/mixed stream, as they finish
      operationId: streamJobFrames
      security:
      - bearerAuth: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: the job's id, as POST /v1/jobs gave it
          title: Job Id
        description: the job's id, as POST /v1/jobs gave it
      responses:
        '200':
          description: 'A multipart/mixed stream (boundary in the Content-Type). Each part is one done
            frame: Content-Type image/x-exr, Content-ID <frame-N>, X-Isomarch-Frame N, ETag and Content-Length;
            the frames already done come first, in frame order, then the others as they finish. When the
            job is terminal (done, failed or canceled) a last part, Content-Type application/json and
            Content-ID <summary>, gives the job''s id and state, the frames sent and every frame not sent
            with its state and error; then the closing boundary. A job deleted meanwhile ends the stream
            with state ''deleted''; a service shutting down ends it early with the job''s state then (queued
            or running): ask again for the rest.'
          content:
            multipart/mixed:
              schema:
                type: string
                format: binary
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No job with that id (or it was deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '406':
          description: 'The request does not accept multipart/mixed: send ''Accept: multipart/mixed''
            (each frame alone is at frames[].href of the job).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: job_id is not a job id (1 to 64 letters, digits, '_' or '-').
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      description: 'Served only to a request whose Accept header allows multipart/mixed (with q > 0, e.g.
        ''Accept: multipart/mixed''); any other Accept, or none, is answered 406 not_acceptable, field
        ''Accept''. Each frame alone is at the job''s frames[].href (image/x-exr).'
  /v1/jobs/{job_id}/events:
    get:
      tags:
      - jobs
      summary: The job's event log as Server-Sent Events, until the job is terminal
      operationId: streamJobEvents
      security:
      - bearerAuth: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: the job's id, as POST /v1/jobs gave it
          title: Job Id
        description: the job's id, as POST /v1/jobs gave it
      - name: Last-Event-ID
        in: header
        required: false
        schema:
          description: resume after this event (what an EventSource sends on reconnect)
          title: Last-Event-Id
          type: integer
          maximum: 4611686018427387904
          minimum: 0
        description: resume after this event (what an EventSource sends on reconnect)
      responses:
        '200':
          description: 'Server-Sent Events of the job''s event log, oldest first: ''id:'' is the event''s
            number (1, 2, ... per job), ''event:'' its type (''job'' for a state change, ''frame.started'',
            ''frame.done'', ''frame.failed'', ...), ''data:'' a JSON object: the event''s own fields (state
            for ''job''; frame, attempt and more for a frame event) and job_id and at (Unix seconds).
            A reconnect with Last-Event-ID gets the events after that one. The stream ends after the job''s
            terminal event (at once for a job that is already terminal and has nothing newer); a comment
            line keeps an idle connection alive.'
          content:
            text/event-stream:
              schema:
                type: string
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No job with that id (or it was deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: job_id is not a job id, or Last-Event-ID is not a non-negative integer.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/jobs/{job_id}/cancel:
    post:
      tags:
      - jobs
      summary: 'Cancel a job: queued frames now, running ones at their next cancel poll'
      operationId: cancelJob
      security:
      - bearerAuth: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: the job's id, as POST /v1/jobs gave it
          title: Job Id
        description: the job's id, as POST /v1/jobs gave it
      responses:
        '202':
          description: 'The cancel was taken: queued frames are canceled now, running ones at their next
            cancel poll (a frame that finishes first is kept). The job is canceled once nothing runs.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '200':
          description: 'The job was already terminal: nothing to cancel.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No job with that id (or it was deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: job_id is not a job id (1 to 64 letters, digits, '_' or '-').
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '507':
          description: 'Insufficient Storage: the server''s disk (its job store or its frames) is full,
            so the change could not be written and nothing was changed (code insufficient_storage). Try
            again after Retry-After seconds; GET /v1/health says ''degraded'' meanwhile.'
          headers:
            Retry-After:
              description: seconds to wait before trying again
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/jobs/{job_id}/retry:
    post:
      tags:
      - jobs
      summary: Queue a job's failed and canceled frames again
      operationId: retryJob
      security:
      - bearerAuth: []
      parameters:
      - name: job_id
        in: path
        required: true
        schema:
          type: string
          maxLength: 64
          pattern: ^[A-Za-z0-9_-]{1,64}$
          description: the job's id, as POST /v1/jobs gave it
          title: Job Id
        description: the job's id, as POST /v1/jobs gave it
      responses:
        '202':
          description: Every failed and canceled frame is queued again.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Job'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No job with that id (or it was deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '409':
          description: The job has no failed or canceled frame to retry, or a stored mesh file it names
            was deleted since it finished (field mesh.file; upload it again first).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: job_id is not a job id (1 to 64 letters, digits, '_' or '-').
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '507':
          description: 'Insufficient Storage: the server''s disk (its job store or its frames) is full,
            so the change could not be written and nothing was changed (code insufficient_storage). Try
            again after Retry-After seconds; GET /v1/health says ''degraded'' meanwhile.'
          headers:
            Retry-After:
              description: seconds to wait before trying again
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/meshes:
    post:
      tags:
      - meshes
      summary: Store a mesh or point file (a particle cache) under its SHA-256
      operationId: submitMesh
      security:
      - bearerAuth: []
      parameters:
      - name: format
        in: query
        required: false
        schema:
          description: 'the file''s format, checked against its contents (default: told from them)'
          title: Format
          enum:
          - obj
          - ply
          - npy
          - npz
          type: string
        description: 'the file''s format, checked against its contents (default: told from them)'
      responses:
        '201':
          description: The file, stored.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StoredMesh'
          headers:
            Location:
              description: the file's URL, /v1/meshes/{id}
              schema:
                type: string
        '200':
          description: 'The service has this file already (same SHA-256): its record, unchanged. Nothing
            was read or stored.'
          headers:
            Location:
              description: the file's URL, /v1/meshes/{id}
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StoredMesh'
        '400':
          description: The body cannot be read (bad Content-Length).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '413':
          description: The file is larger than max_mesh_upload_bytes (limit and setting say so); nothing
            was stored.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '415':
          description: 'The Content-Type names a format the service does not read (STL, or another type):
            send one of the documented types, or application/octet-stream.'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'The file cannot be read (field body: the message says why, e.g. a PLY header without
            end_header, a vertex with 2 coordinates, a negative radius at index 17), has more points than
            max_vertices (code limit_exceeded), or its contents are not the format that format or Content-Type
            names (field format or Content-Type).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '507':
          description: 'Insufficient Storage: the storage root''s disk is full; nothing was stored or
            removed. Try again after Retry-After seconds.'
          headers:
            Retry-After:
              description: seconds to wait before trying again
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      requestBody:
        required: true
        description: 'The file itself: OBJ (vertices; faces ignored), PLY (ascii or binary; vertex properties
          radius / pscale / scale and strength / density read as per-point attributes), NPY ((N, 3), (N,
          4) with radius, (N, 5) with radius and strength) or NPZ (P or positions, radius / pscale, strength
          / density). The format is told from the contents; Content-Type may name it (model/obj, application/x-ply,
          application/x-npy, application/x-npz) or be application/octet-stream. STL is not read: convert
          it to PLY or OBJ. At most max_mesh_upload_bytes, and max_vertices points.'
        content:
          application/octet-stream:
            schema:
              type: string
              format: binary
          model/obj:
            schema:
              type: string
              format: binary
          application/x-ply:
            schema:
              type: string
              format: binary
          model/x-ply:
            schema:
              type: string
              format: binary
          application/x-npy:
            schema:
              type: string
              format: binary
          application/x-npz:
            schema:
              type: string
              format: binary
    get:
      tags:
      - meshes
      summary: Stored mesh and point files, oldest first
      operationId: listMeshes
      security:
      - bearerAuth: []
      parameters:
      - name: limit
        in: query
        required: false
        schema:
          type: integer
          maximum: 10000
          minimum: 1
          description: files per page
          default: 1000
          title: Limit
        description: files per page
      - name: offset
        in: query
        required: false
        schema:
          type: integer
          maximum: 2147483647
          minimum: 0
          description: files to skip
          default: 0
          title: Offset
        description: files to skip
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/MeshList'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: limit or offset is out of range.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/meshes/{mesh_id}:
    get:
      tags:
      - meshes
      summary: 'A stored file''s record: format, points, size'
      operationId: fetchMesh
      security:
      - bearerAuth: []
      parameters:
      - name: mesh_id
        in: path
        required: true
        schema:
          type: string
          minLength: 64
          maxLength: 64
          pattern: ^[0-9a-f]{64}$
          description: 'the file''s id: the SHA-256 of its bytes, as POST /v1/meshes answered it'
          title: Mesh Id
        description: 'the file''s id: the SHA-256 of its bytes, as POST /v1/meshes answered it'
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/StoredMesh'
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No stored file with that id (never uploaded, or deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'mesh_id is not a mesh id (the SHA-256 of the file: 64 lower-case hex digits).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
    head:
      tags:
      - meshes
      summary: Whether the service has a file (200) or not (404), without a body
      operationId: checkMesh
      security:
      - bearerAuth: []
      parameters:
      - name: mesh_id
        in: path
        required: true
        schema:
          type: string
          minLength: 64
          maxLength: 64
          pattern: ^[0-9a-f]{64}$
          description: 'the file''s id: the SHA-256 of its bytes, as POST /v1/meshes answered it'
          title: Mesh Id
        description: 'the file''s id: the SHA-256 of its bytes, as POST /v1/meshes answered it'
      responses:
        '200':
          description: The file is stored (a client need not upload it).
          headers:
            X-Isomarch-Vertices:
              description: points the file holds
              schema:
                type: integer
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No stored file with that id (never uploaded, or deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'mesh_id is not a mesh id (the SHA-256 of the file: 64 lower-case hex digits).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
    delete:
      tags:
      - meshes
      summary: Remove a stored file no unfinished job names
      operationId: deleteMesh
      security:
      - bearerAuth: []
      parameters:
      - name: mesh_id
        in: path
        required: true
        schema:
          type: string
          minLength: 64
          maxLength: 64
          pattern: ^[0-9a-f]{64}$
          description: 'the file''s id: the SHA-256 of its bytes, as POST /v1/meshes answered it'
          title: Mesh Id
        description: 'the file''s id: the SHA-256 of its bytes, as POST /v1/meshes answered it'
      responses:
        '204':
          description: The file is removed.
        '401':
          description: The service has a token and the request does not carry it.
          headers:
            WWW-Authenticate:
              description: Bearer
              schema:
                type: string
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '404':
          description: No stored file with that id (never uploaded, or deleted).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '409':
          description: A job that is not finished (queued or running) names the file; the message lists
            them. Cancel or delete them, or wait for them to finish. A finished job that named it keeps
            its frames, but its retry is refused until the file is uploaded again.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '422':
          description: 'mesh_id is not a mesh id (the SHA-256 of the file: 64 lower-case hex digits).'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error; the body carries only the request id.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '507':
          description: 'Insufficient Storage: the storage root''s disk is full; nothing was stored or
            removed. Try again after Retry-After seconds.'
          headers:
            Retry-After:
              description: seconds to wait before trying again
              schema:
                type: integer
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/health:
    get:
      tags:
      - service
      summary: 'Liveness and readiness: status, reasons, render queue, job queue and limits'
      description: 'Always open (no token). ''status'' is ''ok'', or ''degraded'' with ''reasons'' (component
        and words: the job store''s or the frames'' disk full, under min_free_disk_bytes or not writable;
        in farm mode Redis not answering, or no worker with a live heartbeat). The checks are cheap: a
        probe may ask every second.


        Without ''strict'' the answer is 200 even while degraded: a liveness probe (restarting the service
        mends neither a full disk nor a Redis outage). With strict=1 it is a readiness probe for load
        balancers and orchestrators: while degraded it answers 503, with the Error body (code ''degraded'',
        every reason in its message).'
      operationId: fetchHealth
      parameters:
      - name: strict
        in: query
        required: false
        schema:
          type: boolean
          description: 'readiness: answer 503 (the Error body, code ''degraded'') while degraded; without
            it, 200 with the Health body whatever the status (liveness)'
          default: false
          title: Strict
        description: 'readiness: answer 503 (the Error body, code ''degraded'') while degraded; without
          it, 200 with the Health body whatever the status (liveness)'
      responses:
        '200':
          description: 'ok, or (without strict) degraded: the Health body says which'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Health'
        '422':
          description: strict is not a boolean (1, 0, true, false...).
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '503':
          description: 'strict=1 and the service is degraded: code ''degraded'', the message gives every
            reason as ''component: reason'' (without strict, the Health body has them by component)'
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
  /v1/devices:
    get:
      tags:
      - service
      summary: The OpenCL devices visible to the service, and which ones render
      operationId: listDevices
      responses:
        '200':
          description: Successful Response
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/DeviceList'
        '401':
          description: The service has a token and the request lacks it.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      security:
      - bearerAuth: []
  /metrics:
    get:
      tags:
      - service
      summary: 'Prometheus metrics: requests, render times, queue depth, errors, job frames'
      operationId: fetchMetrics
      responses:
        '200':
          description: Prometheus text exposition format
          content:
            text/plain:
              schema:
                type: string
        '401':
          description: The service has a token and the request lacks it.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
        '500':
          description: An unexpected error.
          content:
            application/json:
              schema:
                $ref: '#/components/schemas/Error'
      security:
      - bearerAuth: []
components:
  schemas:
    Animate:
      additionalProperties: false
      description: '``count`` frames with values interpolated along ``tracks``.'
      properties:
        count:
          description: number of frames (at most the service's max_job_frames); each frame's track values
            count against max_job_expanded_bytes
          maximum: 100000
          minimum: 1
          title: Count
          type: integer
        tracks:
          description: the animated values
          items:
            $ref: '#/components/schemas/Track'
          title: Tracks
          type: array
      required:
      - count
      title: Animate
      type: object
    Camera:
      additionalProperties: false
      description: 'Pinhole camera of FIELD.md section 5.


        Rules across fields (422 validation_error, field ''camera''): look_at != position; up is not zero
        and not parallel to the view direction look_at - position; far > near.'
      properties:
        position:
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
            minimum: -100000000.0
            maximum: 100000000.0
          - type: number
            minimum: -100000000.0
            maximum: 100000000.0
          - type: number
            minimum: -100000000.0
            maximum: 100000000.0
          title: Position
          type: array
          description: The eye, world units; each |coordinate| <= 1e+08.
        look_at:
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
            minimum: -100000000.0
            maximum: 100000000.0
          - type: number
            minimum: -100000000.0
            maximum: 100000000.0
          - type: number
            minimum: -100000000.0
            maximum: 100000000.0
          title: Look At
          type: array
          description: The point looked at; must differ from position. Each |coordinate| <= 1e+08.
        up:
          default:
          - 0.0
          - 1.0
          - 0.0
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
          - type: number
          - type: number
          title: Up
          type: array
          description: Not zero, and not parallel to look_at - position.
        fov_y_deg:
          description: vertical field of view in degrees, 0.001 <= fov_y_deg < 180
          exclusiveMaximum: 180
          minimum: 0.001
          title: Fov Y Deg
          type: number
        width:
          maximum: 65536
          minimum: 1
          title: Width
          type: integer
        height:
          maximum: 65536
          minimum: 1
          title: Height
          type: integer
        near:
          default: 0.0
          minimum: 0
          title: Near
          type: number
        far:
          anyOf:
          - exclusiveMinimum: 0
            type: number
          - type: 'null'
          default: null
          title: Far
          description: Greater than near, when given.
      required:
      - position
      - look_at
      - fov_y_deg
      - width
      - height
      title: Camera
      type: object
    Channel:
      description: Optional output channel groups (R, G, B, A, Z are always written).
      enum:
      - N
      - P
      - T
      - cost
      title: Channel
      type: string
    Device:
      properties:
        platform:
          type: string
          title: Platform
        device:
          type: string
          title: Device
        type:
          type: string
          title: Type
          description: OpenCL device type, e.g. 'CPU' or 'GPU'
        selected:
          type: boolean
          title: Selected
          description: whether a renderer of this service runs on it
      additionalProperties: false
      type: object
      required:
      - platform
      - device
      - type
      - selected
      title: Device
      description: One OpenCL device visible to the service.
    DeviceList:
      properties:
        devices:
          items:
            $ref: '#/components/schemas/Device'
          type: array
          title: Devices
      additionalProperties: false
      type: object
      required:
      - devices
      title: DeviceList
      description: The OpenCL devices visible to the service.
    Error:
      properties:
        code:
          type: string
          enum:
          - bad_request
          - validation_error
          - limit_exceeded
          - payload_too_large
          - unsupported_media_type
          - unauthorized
          - not_found
          - method_not_allowed
          - queue_full
          - render_timeout
          - render_failed
          - conflict
          - not_ready
          - not_acceptable
          - insufficient_storage
          - degraded
          - internal_error
          title: Code
          description: machine-readable error kind
        message:
          type: string
          title: Message
          description: what went wrong and, where possible, how to fix it
        field:
          anyOf:
          - type: string
          - type: 'null'
          title: Field
          description: the offending field (the first one, when there are several)
        limit:
          anyOf:
          - type: integer
          - type: number
          - type: string
          - type: 'null'
          title: Limit
          description: the limit exceeded
        setting:
          anyOf:
          - type: string
          - type: 'null'
          title: Setting
          description: the service setting that sets that limit, e.g. 'max_pixels'
        errors:
          items:
            $ref: '#/components/schemas/FieldError'
          type: array
          title: Errors
          description: every field error found (validation errors)
        request_id:
          anyOf:
          - type: string
          - type: 'null'
          title: Request Id
          description: the X-Request-Id of the request
      additionalProperties: false
      type: object
      required:
      - code
      - message
      title: Error
      description: The body of every 4xx and 5xx response.
    Falloff:
      description: The kernel k(q) of FIELD.md section 2, with q = |p - v|^2 / R^2.
      enum:
      - linear
      - soft
      - wyvill
      - blinn
      - inverse_square
      title: Falloff
      type: string
    FieldError:
      properties:
        field:
          anyOf:
          - type: string
          - type: 'null'
          title: Field
          description: dotted path of the field in the scene document (pydantic's loc joined with '.',
            e.g. 'camera.width'); null for the document as a whole
        message:
          type: string
          title: Message
        type:
          type: string
          title: Type
          description: machine-readable kind, e.g. 'less_than_equal'
        limit:
          anyOf:
          - type: integer
          - type: number
          - type: string
          - type: 'null'
          title: Limit
          description: the bound that was violated, where there is one
      additionalProperties: false
      type: object
      required:
      - field
      - message
      - type
      title: FieldError
      description: One problem with one field of the request.
    FieldSpec:
      additionalProperties: false
      description: 'The density field: one falloff for all vertices, a threshold, optional noise.'
      properties:
        falloff:
          $ref: '#/components/schemas/Falloff'
        threshold:
          description: the iso-value T of the surface F = T, at least 1e-30
          minimum: 1.0e-30
          title: Threshold
          type: number
        sharpness:
          default: 4.0
          description: Blinn's b in exp(-b q); used by the blinn falloff only
          exclusiveMinimum: 0
          maximum: 1000000.0
          title: Sharpness
          type: number
        noise:
          anyOf:
          - $ref: '#/components/schemas/Noise'
          - type: 'null'
          default: null
      required:
      - falloff
      - threshold
      title: FieldSpec
      type: object
    FrameCounts:
      properties:
        queued:
          type: integer
          title: Queued
          default: 0
        running:
          type: integer
          title: Running
          default: 0
        done:
          type: integer
          title: Done
          default: 0
        failed:
          type: integer
          title: Failed
          default: 0
        canceled:
          type: integer
          title: Canceled
          default: 0
      additionalProperties: false
      type: object
      title: FrameCounts
      description: How many of a job's frames are in each state.
    FrameState:
      type: string
      enum:
      - queued
      - running
      - done
      - failed
      - canceled
      title: FrameState
    GridSettings:
      additionalProperties: false
      description: Quality knobs of the grid method (the 2005 note's method).
      properties:
        resolution:
          anyOf:
          - maximum: 4096
            minimum: 4
            type: integer
          - const: auto
            type: string
          default: auto
          description: 'cells along the longest axis of the surface''s bounding box; ''auto'': so that
            a cell covers about cell_pixels pixels on screen (the box''s bounding sphere as the camera
            sees it, at most the image''s diagonal) and is no larger than the vertices'' median support
            radius, rounded to the nearest of 20, 40, 80 and 160 (the frame''s stats give the choice:
            resolution, resolution_from, footprint_px)'
          title: Resolution
        cell_pixels:
          default: 4.0
          description: 'with resolution ''auto'': the size of a cell on screen, in pixels (smaller: a
            finer grid, more preparation, fewer cells for a ray to walk)'
          maximum: 64
          minimum: 1
          title: Cell Pixels
          type: number
        substeps:
          default: 4
          deprecated: true
          description: 'no effect: the grid finds the exact first root of the trilinear interpolant in
            each cell it crosses (accepted so that older documents still validate)'
          maximum: 64
          minimum: 1
          title: Substeps
          type: integer
        no_miss:
          anyOf:
          - type: boolean
          - const: auto
            type: string
          default: auto
          description: 'trace the cells whose corners agree but whose conservative bound on F admits a
            crossing (''maybe'' cells: sub-cell features, grazing rims) on the true field with Lipschitz-safe
            steps (segment tracing), so no crossing wider than the smallest step is missed (false: only
            the corners'' interpolant, faster where sub-cell features do not matter, and it misses them).
            ''auto'': on, except for inverse_square with more than 16 vertices, where every vertex reaches
            every point and each safe step''s bounds sum them all (on a 1,000-vertex cloud at 1280x720,
            2.3-3x the interpolant''s render time)'
          title: No Miss
        front:
          default: octree
          description: 'how bricks are found: ''octree'' descends from the whole box through boxes whose
            bound on F straddles T (complete); ''vertex'' spreads from the bricks holding vertices while
            the bound reaches T (the 2005 note''s front; misses surfaces that rise between weak vertices
            once cells are small)'
          enum:
          - octree
          - vertex
          title: Front
          type: string
      title: GridSettings
      type: object
    Health:
      properties:
        status:
          type: string
          enum:
          - ok
          - degraded
          title: Status
          description: '''ok'', or ''degraded'' while something needs an operator (reasons says what):
            a disk of the job store or of the frames full (a write failed with no success since), under
            min_free_disk_bytes or not writable; in farm mode Redis unreachable or no live worker. The
            service still answers reads, and renders.'
        reasons:
          items:
            $ref: '#/components/schemas/HealthReason'
          type: array
          title: Reasons
          description: what makes the status 'degraded', by component (empty when ok)
        problems:
          items:
            type: string
          type: array
          title: Problems
          description: the reasons' words alone (empty when ok)
        version:
          type: string
          title: Version
        queue:
          $ref: '#/components/schemas/QueueState'
        jobs:
          $ref: '#/components/schemas/JobsHealth'
        limits:
          $ref: '#/components/schemas/Limits'
        render_timeout_s:
          type: number
          title: Render Timeout S
      additionalProperties: false
      type: object
      required:
      - status
      - version
      - queue
      - jobs
      - limits
      - render_timeout_s
      title: Health
      description: Liveness and readiness of the service.
    HealthReason:
      properties:
        component:
          type: string
          enum:
          - storage
          - redis
          - workers
          title: Component
          description: 'storage: the job store''s or the frames'' disk (full, under min_free_disk_bytes,
            or not writable); redis: the farm''s Redis does not answer; workers: no farm worker has a
            live heartbeat'
        reason:
          type: string
          title: Reason
          description: what is wrong, and what it stops
      additionalProperties: false
      type: object
      required:
      - component
      - reason
      title: HealthReason
      description: 'One reason the service is degraded: the part concerned, and what is wrong, in words

        (never a server path or a Redis URL).'
    Job:
      properties:
        id:
          type: string
          title: Id
        name:
          type: string
          title: Name
        priority:
          type: integer
          title: Priority
        state:
          $ref: '#/components/schemas/JobState'
        cancel_requested:
          type: boolean
          title: Cancel Requested
        frame_count:
          type: integer
          title: Frame Count
        first_frame:
          type: integer
          title: First Frame
          description: 'the number of the first frame (the document''s first_frame): the frames are first_frame
            ... first_frame + frame_count - 1'
        method_reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Method Reason
          description: 'render.method ''auto'': the method every frame that says ''auto'' runs, chosen
            once for the whole job on the first such frame (so an animation never switches methods between
            frames), and why (the cost model''s prediction, as POST /v1/render/check''s method_reason);
            null when no frame says ''auto'''
        counts:
          $ref: '#/components/schemas/FrameCounts'
        progress:
          type: number
          title: Progress
          description: done frames / frame_count, from 0 to 1
        eta_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Eta S
          description: estimated seconds until the last frame is done; null until a frame is
        timings:
          $ref: '#/components/schemas/JobTimings'
        links:
          $ref: '#/components/schemas/JobLinks'
        attempts:
          type: integer
          title: Attempts
          description: frame starts over all frames (restarts and retries count)
        frames:
          items:
            $ref: '#/components/schemas/JobFrame'
          type: array
          title: Frames
      additionalProperties: false
      type: object
      required:
      - id
      - name
      - priority
      - state
      - cancel_requested
      - frame_count
      - first_frame
      - counts
      - progress
      - eta_s
      - timings
      - links
      - attempts
      - frames
      title: Job
      description: The job resource (GET /v1/jobs/{job_id}).
    JobDocument:
      additionalProperties: false
      description: 'What POST /v1/jobs takes: a scene and one merge patch of it per frame.


        Limits: the body is at most max_body_bytes; at most max_job_frames frames (a service

        setting, 10,000 by default, never more than 100,000); and the work of checking the frames

        is bounded. The scene is validated once and each frame''s patch against it: every frame''s

        patch (animate tracks expanded), each scene section (mesh, field, camera, render) a patch

        changes, validated again for its frame, and 24 bytes per mesh vertex for each distinct

        mesh, field and render settings of the frames (their grid-cell estimate) count, in bytes

        of JSON, against max_job_expanded_bytes (64 MiB by default); past it the job is refused

        with a 422 limit_exceeded naming that setting. Moving the camera costs a few hundred bytes

        a frame; a frame that replaces the vertices costs the mesh, a frame that names a stored

        file (``"mesh": {"file": "<id>"}``) a few hundred bytes whatever the file holds. Only the

        patches are stored, each frame''s scene is built when it is rendered.


        ``first_frame`` numbers the frames: the patch at index k is frame number first_frame + k

        in every URL, resource, event and EXR header of the job (see the module docstring).


        A job has ''frames'' (at least one patch), ''animate'', or both; with both, ''frames'' has animate.count
        patches (422 validation_error otherwise).'
      properties:
        name:
          default: job
          maxLength: 200
          minLength: 1
          title: Name
          type: string
        priority:
          default: 0
          description: higher runs first; ties run in submission order
          maximum: 100
          minimum: -100
          title: Priority
          type: integer
        first_frame:
          default: 0
          description: 'the number of the first frame (studios start at 1001): frame k of the document
            is number first_frame + k, in the frame URLs (/v1/jobs/{id}/frames/{number}), the job''s frames,
            the events and the EXR header; errors still name the document''s path (frames.<k>...)'
          maximum: 10000000
          minimum: -1000000
          title: First Frame
          type: integer
        scene:
          additionalProperties: true
          description: the scene every frame starts from
          title: Scene
          type: object
        frames:
          anyOf:
          - items:
              additionalProperties: true
              type: object
            maxItems: 100000
            type: array
            minItems: 1
          - type: 'null'
          default: null
          description: 'one JSON merge patch (RFC 7396) of the scene per frame; {} renders it as is (at
            most max_job_frames of them; each counts against max_job_expanded_bytes). A mesh section (here
            or in the scene) may name a stored file instead of vertices, {"mesh": {"file": "<id>"}} with
            the id POST /v1/meshes gave: its points replace mesh.vertices, its per-point radius and strength
            the single numbers; an id that is not stored is a 422 at frames.<k>.mesh.file'
          title: Frames
        animate:
          anyOf:
          - $ref: '#/components/schemas/Animate'
          - type: 'null'
          default: null
      required:
      - scene
      title: JobDocument
      type: object
      anyOf:
      - required:
        - frames
        properties:
          frames:
            type: array
      - required:
        - animate
        properties:
          animate:
            type: object
    JobFrame:
      properties:
        frame:
          type: integer
          title: Frame
          description: 'the frame number: the job''s first_frame plus the frame''s index in the job document
            (0, 1, ... by default; 1001, 1002, ... with first_frame 1001); its URL is /v1/jobs/{job_id}/frames/{frame}'
        state:
          $ref: '#/components/schemas/FrameState'
        attempts:
          type: integer
          title: Attempts
          description: times the frame was started (a restart counts)
        failures:
          type: integer
          title: Failures
          description: failed tries since the last retry
        error:
          anyOf:
          - type: string
          - type: 'null'
          title: Error
          description: 'why the last try failed, in words (never an exception''s type, message or a server
            path: the server log has those, under the task it names)'
        started_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Started At
          description: start of the last attempt (Unix seconds)
        finished_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Finished At
          description: end of the last attempt (Unix seconds)
        render_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Render S
          description: the renderer's time for the frame
        total_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Total S
          description: task start to file written (render, EXR encoding, write)
        worker:
          anyOf:
          - type: string
          - type: 'null'
          title: Worker
          description: the worker that rendered it
        bytes:
          anyOf:
          - type: integer
          - type: 'null'
          title: Bytes
          description: size of the EXR file, once done
        sha256:
          anyOf:
          - type: string
          - type: 'null'
          title: Sha256
          description: SHA-256 of the EXR file (its ETag), once done
        href:
          type: string
          title: Href
          description: GET it for the EXR (409 until it is done)
      additionalProperties: false
      type: object
      required:
      - frame
      - state
      - attempts
      - failures
      - error
      - started_at
      - finished_at
      - render_s
      - total_s
      - worker
      - bytes
      - sha256
      - href
      title: JobFrame
      description: One frame of a job.
    JobLinks:
      properties:
        self:
          type: string
          title: Self
        frames:
          type: string
          title: Frames
          description: 'every frame, streamed (Accept: multipart/mixed)'
        events:
          type: string
          title: Events
          description: the event log (text/event-stream)
        cancel:
          type: string
          title: Cancel
        retry:
          type: string
          title: Retry
      additionalProperties: false
      type: object
      required:
      - self
      - frames
      - events
      - cancel
      - retry
      title: JobLinks
      description: Where the job's parts are.
    JobList:
      properties:
        jobs:
          items:
            $ref: '#/components/schemas/JobSummary'
          type: array
          title: Jobs
        limit:
          type: integer
          title: Limit
        offset:
          type: integer
          title: Offset
      additionalProperties: false
      type: object
      required:
      - jobs
      - limit
      - offset
      title: JobList
      description: Jobs, newest first.
    JobState:
      type: string
      enum:
      - queued
      - running
      - done
      - failed
      - canceled
      title: JobState
    JobSummary:
      properties:
        id:
          type: string
          title: Id
        name:
          type: string
          title: Name
        priority:
          type: integer
          title: Priority
        state:
          $ref: '#/components/schemas/JobState'
        cancel_requested:
          type: boolean
          title: Cancel Requested
        frame_count:
          type: integer
          title: Frame Count
        first_frame:
          type: integer
          title: First Frame
          description: 'the number of the first frame (the document''s first_frame): the frames are first_frame
            ... first_frame + frame_count - 1'
        method_reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Method Reason
          description: 'render.method ''auto'': the method every frame that says ''auto'' runs, chosen
            once for the whole job on the first such frame (so an animation never switches methods between
            frames), and why (the cost model''s prediction, as POST /v1/render/check''s method_reason);
            null when no frame says ''auto'''
        counts:
          $ref: '#/components/schemas/FrameCounts'
        progress:
          type: number
          title: Progress
          description: done frames / frame_count, from 0 to 1
        eta_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Eta S
          description: estimated seconds until the last frame is done; null until a frame is
        timings:
          $ref: '#/components/schemas/JobTimings'
        links:
          $ref: '#/components/schemas/JobLinks'
      additionalProperties: false
      type: object
      required:
      - id
      - name
      - priority
      - state
      - cancel_requested
      - frame_count
      - first_frame
      - counts
      - progress
      - eta_s
      - timings
      - links
      title: JobSummary
      description: A job without its frame list (GET /v1/jobs).
    JobTimings:
      properties:
        created_at:
          type: number
          title: Created At
        started_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Started At
          description: the first frame's start; null before it
        finished_at:
          anyOf:
          - type: number
          - type: 'null'
          title: Finished At
          description: when the job reached its terminal state; null before
        elapsed_s:
          anyOf:
          - type: number
          - type: 'null'
          title: Elapsed S
          description: finished_at (or now, while it runs) minus started_at; null before a start
      additionalProperties: false
      type: object
      required:
      - created_at
      - started_at
      - finished_at
      - elapsed_s
      title: JobTimings
      description: When the job was submitted, started and finished (Unix seconds).
    JobsHealth:
      properties:
        mode:
          type: string
          enum:
          - embedded
          - farm
          title: Mode
        workers:
          type: integer
          title: Workers
          description: 'frames rendered at once: one per device (embedded), the RQ workers registered
            on the farm''s queue, counted every few seconds (farm; at least 1)'
        frames:
          $ref: '#/components/schemas/FrameCounts'
          description: frames of every stored job, by state
      additionalProperties: false
      type: object
      required:
      - mode
      - workers
      - frames
      title: JobsHealth
      description: 'The job queue: its mode, how many frames it renders at once, its frames by state.'
    Limits:
      properties:
        max_pixels:
          type: integer
          title: Max Pixels
        max_vertices:
          type: integer
          title: Max Vertices
        max_grid_cells:
          type: integer
          title: Max Grid Cells
        max_march_steps:
          type: integer
          title: Max March Steps
        max_sample_rays:
          type: integer
          title: Max Sample Rays
          description: 'pixels x render.samples^2: an antialiased frame''s rays at the most'
        max_mesh_file_bytes:
          type: integer
          title: Max Mesh File Bytes
        max_body_bytes:
          type: integer
          title: Max Body Bytes
        max_scene_bytes:
          type: integer
          title: Max Scene Bytes
        max_mesh_upload_bytes:
          type: integer
          title: Max Mesh Upload Bytes
          description: size of one file for POST /v1/meshes
      additionalProperties: false
      type: object
      required:
      - max_pixels
      - max_vertices
      - max_grid_cells
      - max_march_steps
      - max_sample_rays
      - max_mesh_file_bytes
      - max_body_bytes
      - max_scene_bytes
      - max_mesh_upload_bytes
      title: Limits
      description: The limits this service enforces before a render is queued.
    MarchSettings:
      additionalProperties: false
      description: Quality knobs of the plain ray-marching baseline.
      properties:
        steps:
          default: 640
          description: fixed steps across the longest axis of the surface's bounding box (step = longest
            extent / steps)
          maximum: 65536
          minimum: 4
          title: Steps
          type: integer
      title: MarchSettings
      type: object
    Mesh:
      additionalProperties: false
      description: 'The base mesh: vertices with a support radius and a strength each (or one for all).


        Each vertex coordinate |x| <= 1e+08; a radius or strength list has one value per vertex (422 validation_error,
        field ''mesh'', otherwise).'
      properties:
        vertices:
          description: vertex positions, world units
          items:
            maxItems: 3
            minItems: 3
            prefixItems:
            - type: number
              minimum: -100000000.0
              maximum: 100000000.0
            - type: number
              minimum: -100000000.0
              maximum: 100000000.0
            - type: number
              minimum: -100000000.0
              maximum: 100000000.0
            type: array
          minItems: 1
          title: Vertices
          type: array
        radius:
          anyOf:
          - maximum: 1000000000000000.0
            minimum: 1.0e-15
            type: number
          - items:
              maximum: 1000000000000000.0
              minimum: 1.0e-15
              type: number
            type: array
          description: support radius R, 1e-15 <= R <= 1e15, one number or one per vertex
          title: Radius
        strength:
          anyOf:
          - maximum: 1.0e+20
            minimum: -1.0e+20
            type: number
          - items:
              maximum: 1.0e+20
              minimum: -1.0e+20
              type: number
            type: array
          default: 1.0
          description: strength s (any sign, |s| <= 1e20), one number or one per vertex
          title: Strength
      required:
      - vertices
      - radius
      title: Mesh
      type: object
    MeshList:
      properties:
        meshes:
          items:
            $ref: '#/components/schemas/StoredMesh'
          type: array
          title: Meshes
        limit:
          type: integer
          title: Limit
        offset:
          type: integer
          title: Offset
      additionalProperties: false
      type: object
      required:
      - meshes
      - limit
      - offset
      title: MeshList
      description: Stored files, oldest first.
    Noise:
      additionalProperties: false
      description: fBm of Perlin's improved noise multiplied into the density (FIELD.md section 3).
      properties:
        amplitude:
          maximum: 1000.0
          minimum: 0
          title: Amplitude
          type: number
        frequency:
          exclusiveMinimum: 0
          maximum: 1000000.0
          title: Frequency
          type: number
        octaves:
          default: 1
          maximum: 12
          minimum: 1
          title: Octaves
          type: integer
        lacunarity:
          default: 2.0
          exclusiveMinimum: 0
          maximum: 16
          title: Lacunarity
          type: number
        gain:
          default: 0.5
          maximum: 4
          minimum: 0
          title: Gain
          type: number
        offset:
          default:
          - 0.0
          - 0.0
          - 0.0
          maxItems: 3
          minItems: 3
          prefixItems:
          - type: number
          - type: number
          - type: number
          title: Offset
          type: array
      required:
      - amplitude
      - frequency
      title: Noise
      type: object
    QueueState:
      properties:
        devices:
          type: integer
          title: Devices
          description: renderers, one render at a time each
        running:
          type: integer
          title: Running
        waiting:
          type: integer
          title: Waiting
        capacity:
          type: integer
          title: Capacity
          description: 'running plus waiting renders accepted; beyond it: 503'
      additionalProperties: false
      type: object
      required:
      - devices
      - running
      - waiting
      - capacity
      title: QueueState
      description: Renders on the devices and waiting for one.
    RenderCheck:
      properties:
        ok:
          type: boolean
          const: true
          title: Ok
          description: 'always true: a scene that a render would refuse gets that render''s error'
        method:
          type: string
          title: Method
          description: '''grid'', ''march'' or ''segment'': the method the render would run (render.method
            ''auto'' resolved)'
        method_reason:
          anyOf:
          - type: string
          - type: 'null'
          title: Method Reason
          description: 'render.method ''auto'': what it chose and why (the cost model''s prediction);
            null for a method set in the scene'
        width:
          type: integer
          title: Width
        height:
          type: integer
          title: Height
        pixels:
          type: integer
          title: Pixels
        vertices:
          type: integer
          title: Vertices
        cells:
          anyOf:
          - type: integer
          - type: 'null'
          title: Cells
          description: 'dense grid cells (grid method; with grid.resolution ''auto'', of the finest grid
            it can choose, 160 cells along the box: the render may take fewer); null for march and segment'
        grid_shape:
          anyOf:
          - items:
              type: integer
            type: array
          - type: 'null'
          title: Grid Shape
          description: cells along x, y, z, as for cells; null for march and segment
        memory_bytes_estimate:
          anyOf:
          - type: integer
          - type: 'null'
          title: Memory Bytes Estimate
          description: device memory the render needs
        kernel_spec:
          additionalProperties: true
          type: object
          title: Kernel Spec
          description: the compile-time facts that select the kernel variant for this scene
        channels:
          items:
            type: string
          type: array
          title: Channels
          description: EXR channels the frame would have
        limits:
          $ref: '#/components/schemas/Limits'
      additionalProperties: false
      type: object
      required:
      - ok
      - method
      - width
      - height
      - pixels
      - vertices
      - cells
      - grid_shape
      - memory_bytes_estimate
      - kernel_spec
      - channels
      - limits
      title: RenderCheck
      description: What a render of the scene would cost, without rendering it.
    RenderSettings:
      additionalProperties: false
      description: 'How to render: method, quality and output channels.'
      properties:
        method:
          default: grid
          description: 'grid: the 2005 note''s grid (prepared corners, DDA, the interpolant''s first root
            refined on F); march: plain ray marching at fixed steps (the baseline; misses what falls between
            steps); segment: segment tracing, Lipschitz-safe steps on F; auto: the grid or segment tracing,
            whichever a cost model predicts faster for the scene (never march), stated with its reason
            in the frame''s stats (method_reason)'
          enum:
          - grid
          - march
          - segment
          - auto
          title: Method
          type: string
        grid:
          $ref: '#/components/schemas/GridSettings'
          default:
            resolution: auto
            cell_pixels: 4.0
            substeps: 4
            no_miss: auto
            front: octree
        march:
          $ref: '#/components/schemas/MarchSettings'
          default:
            steps: 640
        segment:
          $ref: '#/components/schemas/SegmentSettings'
          default:
            resolution: 65536
        bisect_iters:
          default: 10
          description: bisection steps on a bracketed sign change
          maximum: 60
          minimum: 0
          title: Bisect Iters
          type: integer
        refine_iters:
          default: 8
          description: 'grid method: regula-falsi steps on the true field F around the root found on the
            interpolant (0: keep the interpolant''s root)'
          maximum: 32
          minimum: 0
          title: Refine Iters
          type: integer
        tail_cutoff:
          default: 1.0e-09
          description: 'blinn and inverse_square: a vertex''s term is dropped where it is below tail_cutoff
            * threshold'
          exclusiveMinimum: 0
          maximum: 0.01
          title: Tail Cutoff
          type: number
        channels:
          items:
            $ref: '#/components/schemas/Channel'
          title: Channels
          type: array
        samples:
          default: 1
          description: 'antialiasing: n x n stratified sub-samples per pixel, 1 <= n <= 8 (1: one ray
            through each pixel centre). A is then the covered fraction of the samples, R, G, B their mean
            (premultiplied), Z, T, N and P those of the nearest covered sample, cost their sum (docs/field.md,
            Samples)'
          maximum: 8
          minimum: 1
          title: Samples
          type: integer
        adaptive:
          default: true
          description: 'with samples > 1: trace one ray per pixel first, then the n x n samples only of
            pixels whose 3x3 neighbourhood shows an edge (coverage, a depth jump, a sharp turn of N);
            false: every pixel gets n x n samples'
          title: Adaptive
          type: boolean
        z_background:
          default: 10000000000.0
          description: Z written where A = 0 (finite, so no Inf reaches a file)
          title: Z Background
          type: number
      title: RenderSettings
      type: object
    Scene:
      additionalProperties: false
      description: 'A whole render request: mesh, field, camera and render settings.'
      properties:
        mesh:
          $ref: '#/components/schemas/Mesh'
        field:
          $ref: '#/components/schemas/FieldSpec'
        camera:
          $ref: '#/components/schemas/Camera'
        render:
          $ref: '#/components/schemas/RenderSettings'
          default:
            method: grid
            grid:
              cell_pixels: 4.0
              front: octree
              no_miss: auto
              resolution: auto
              substeps: 4
            march:
              steps: 640
            segment:
              resolution: 65536
            bisect_iters: 10
            refine_iters: 8
            tail_cutoff: 1.0e-09
            channels: []
            samples: 1
            adaptive: true
            z_background: 10000000000.0
      required:
      - mesh
      - field
      - camera
      title: Scene
      type: object
    SegmentSettings:
      additionalProperties: false
      description: 'Segment tracing (Galin et al. 2020): Lipschitz-safe steps on F along the ray.'
      properties:
        resolution:
          default: 65536
          description: the smallest step is the longest extent of the surface's bounding box divided by
            this; where the bound asks for less (a ray grazing the surface) the ray samples at that step,
            so only a pocket thinner than it can be missed
          maximum: 16777216
          minimum: 64
          title: Resolution
          type: integer
      title: SegmentSettings
      type: object
    StoredMesh:
      properties:
        id:
          type: string
          title: Id
          description: 'the SHA-256 of the file''s bytes (64 lower-case hex digits): what a job frame''s
            mesh.file names'
        format:
          type: string
          enum:
          - obj
          - ply
          - npy
          - npz
          title: Format
          description: the file's format, from its contents
        vertices:
          type: integer
          title: Vertices
          description: points the file holds
        bytes:
          type: integer
          title: Bytes
          description: size of the file
        created:
          type: number
          title: Created
          description: when it was first stored (Unix seconds)
        attributes:
          items:
            type: string
            enum:
            - radius
            - strength
          type: array
          title: Attributes
          description: per-point attributes the file carries; they replace the single numbers of a frame's
            mesh section (a per-vertex list there as well is refused)
        href:
          type: string
          title: Href
          description: its URL, /v1/meshes/{id}
      additionalProperties: false
      type: object
      required:
      - id
      - format
      - vertices
      - bytes
      - created
      - attributes
      - href
      title: StoredMesh
      description: A stored mesh or point file.
    Track:
      additionalProperties: false
      description: 'One animated value: ``path`` moves linearly from ``from`` (first frame) to ``to``
        (last).


        ''from'' and ''to'' have the same shape (two numbers, or arrays of the same lengths), and the
        scene member at ''path'' takes that shape (422 validation_error otherwise, naming the frame).'
      properties:
        path:
          description: 'JSON pointer into the scene, e.g. /camera/position


            A JSON pointer (RFC 6901) to a member of the scene, never into a value (the track''s patch
            sets the member whole).'
          title: Path
          type: string
          enum:
          - /mesh
          - /mesh/vertices
          - /mesh/radius
          - /mesh/strength
          - /field
          - /field/falloff
          - /field/threshold
          - /field/sharpness
          - /field/noise
          - /field/noise/amplitude
          - /field/noise/frequency
          - /field/noise/octaves
          - /field/noise/lacunarity
          - /field/noise/gain
          - /field/noise/offset
          - /camera
          - /camera/position
          - /camera/look_at
          - /camera/up
          - /camera/fov_y_deg
          - /camera/width
          - /camera/height
          - /camera/near
          - /camera/far
          - /render
          - /render/method
          - /render/grid
          - /render/grid/resolution
          - /render/grid/cell_pixels
          - /render/grid/substeps
          - /render/grid/no_miss
          - /render/grid/front
          - /render/march
          - /render/march/steps
          - /render/segment
          - /render/segment/resolution
          - /render/bisect_iters
          - /render/refine_iters
          - /render/tail_cutoff
          - /render/channels
          - /render/samples
          - /render/adaptive
          - /render/z_background
        from:
          $ref: '#/components/schemas/TrackValue'
          description: value at the first frame
        to:
          $ref: '#/components/schemas/TrackValue'
          description: value at the last frame
      required:
      - path
      - from
      - to
      title: Track
      type: object
    TrackValue:
      title: TrackValue
      description: 'A track''s end: a finite number, or an array of track ends (a vector, a list of vectors).'
      anyOf:
      - type: number
        minimum: -1.7976931348623157e+308
        maximum: 1.7976931348623157e+308
      - type: array
        items:
          $ref: '#/components/schemas/TrackValue'
  securitySchemes:
    bearerAuth:
      type: http
      description: the service's token, when it has one (setting 'token')
      scheme: bearer
